<!-- train.launch.py for 1 to 4 sims, in XML (installed to share/marl_ros/launch):
       ros2 launch marl_ros train.launch.xml domain:=pst sims:=2
       ros2 launch marl_ros train.launch.xml domain:=gridworld record:=true output:=grid.mcap
     The sims run in /sim0 .. (namespace_prefix), sim k with seed + k; the learner serves them
     all (its `sims` parameter lists the namespaces); record:=true adds the recorder, writing
     every topic to `output`. params_file goes to every node after the launch's own values
     (key its entries by node name: learner, /**/pst_sim, recorder). When the learner stops,
     everything stops. -->
<launch>
  <arg name="domain" default="gridworld" description="gridworld, pst or helicopter"/>
  <arg name="sims" default="1" description="number of sims, 1 to 4 (train.launch.py: any)"/>
  <arg name="namespace_prefix" default="sim"
       description="the sims' namespaces are /(namespace_prefix)(k)"/>
  <arg name="seed" default="0" description="run seed: sim k gets seed + k, the learner seed"/>
  <arg name="record" default="false" description="true: the recorder writes every topic"/>
  <arg name="output" default="train.mcap" description="the recording when record:=true"/>
  <arg name="params_file" default="$(find-pkg-share marl_ros)/launch/no_params.yaml"
       description="a ROS parameter file for every node (its values win)"/>

  <!-- sims outside 1..4 ends the launch with this error (the expression raises it) -->
  <let name="sims_checked" value="$(eval '$(var sims) if 1 &lt;= $(var sims) &lt;= 4 else exec(&quot;raise ValueError(\'train.launch.xml takes sims:=1 to 4, got $(var sims) (train.launch.py: any number)\')&quot;)')"/>
  <!-- the first observation waits for the learner (and the recorder) to listen; each
       include is in a group of its own, which keeps its arguments (seed) to itself -->
  <let name="sim_waits_for" value="$(eval '2 if \'$(var record)\' == \'true\' else 1')"/>
  <group>
    <include file="$(dirname)/sim.launch.xml">
      <arg name="domain" value="$(var domain)"/>
      <arg name="namespace" value="/$(var namespace_prefix)0"/>
      <arg name="seed" value="$(var seed)"/>
      <arg name="wait_for_subscribers" value="$(var sim_waits_for)"/>
      <arg name="params_file" value="$(var params_file)"/>
    </include>
  </group>
  <group if="$(eval '$(var sims) >= 2')">
    <include file="$(dirname)/sim.launch.xml">
      <arg name="domain" value="$(var domain)"/>
      <arg name="namespace" value="/$(var namespace_prefix)1"/>
      <arg name="seed" value="$(eval '$(var seed) + 1')"/>
      <arg name="wait_for_subscribers" value="$(var sim_waits_for)"/>
      <arg name="params_file" value="$(var params_file)"/>
    </include>
  </group>
  <group if="$(eval '$(var sims) >= 3')">
    <include file="$(dirname)/sim.launch.xml">
      <arg name="domain" value="$(var domain)"/>
      <arg name="namespace" value="/$(var namespace_prefix)2"/>
      <arg name="seed" value="$(eval '$(var seed) + 2')"/>
      <arg name="wait_for_subscribers" value="$(var sim_waits_for)"/>
      <arg name="params_file" value="$(var params_file)"/>
    </include>
  </group>
  <group if="$(eval '$(var sims) >= 4')">
    <include file="$(dirname)/sim.launch.xml">
      <arg name="domain" value="$(var domain)"/>
      <arg name="namespace" value="/$(var namespace_prefix)3"/>
      <arg name="seed" value="$(eval '$(var seed) + 3')"/>
      <arg name="wait_for_subscribers" value="$(var sim_waits_for)"/>
      <arg name="params_file" value="$(var params_file)"/>
    </include>
  </group>

  <node pkg="marl_ros" exec="learner" output="screen" on_exit="shutdown">
    <param name="seed" value="$(var seed)"/>
    <param name="wait_for_all_sims" value="$(eval '$(var sims) > 1')"/>
    <!-- with a recorder: act once it hears the episodes -->
    <param name="wait_for_subscribers" value="$(eval '1 if \'$(var record)\' == \'true\' else 0')"/>
    <param from="$(var params_file)"/>
    <param name="sims"
           value="$(eval '[\'/$(var namespace_prefix)%d\' % k for k in range($(var sims))]')"/>
  </node>
  <node pkg="marl_ros" exec="recorder" output="screen" args="-o $(var output)"
        if="$(var record)">
    <param from="$(var params_file)"/>
  </node>
</launch>
