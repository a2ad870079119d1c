<!-- One sim in a namespace (train.launch.xml includes it once per sim):
     ros2 launch marl_ros sim.launch.xml domain:=pst namespace:=/sim3 seed:=3 -->
<launch>
  <arg name="domain" default="gridworld" description="gridworld, pst or helicopter"/>
  <arg name="namespace" default="/sim0" description="the sim's namespace"/>
  <arg name="seed" default="0" description="the sim's run seed"/>
  <arg name="wait_for_subscribers" default="0"
       description="hold the first observation until this many subscribers listen"/>
  <arg name="params_file" default="$(find-pkg-share marl_ros)/launch/no_params.yaml"
       description="a ROS parameter file for the sim (its values win)"/>
  <node pkg="marl_ros" exec="$(var domain)_sim" namespace="$(var namespace)" output="screen">
    <param name="seed" value="$(var seed)"/>
    <param name="wait_for_subscribers" value="$(var wait_for_subscribers)"/>
    <param from="$(var params_file)"/>
  </node>
</launch>
