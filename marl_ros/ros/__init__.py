"""The ROS 2 adapters: the topic contract (`interface`), node plumbing (`node_common`), the
learner and sim nodes, `marl-ros topic`, `marl-ros launch` and child processes (`procs`). The
only layer (with `marl_ros.recording`) that imports rclpy."""
