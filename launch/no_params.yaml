# An empty ROS parameter file: train.launch.xml's and sim.launch.xml's default params_file.
/**:
  ros__parameters: {}
