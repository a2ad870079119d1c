<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>marl_ros</name>
  <version>0.1.0</version>
  <description>
    Multi-action reinforcement learning with a learned relationship between sub-actions
    (matrix-variate-normal regularized GTD, Greedy-GQ and LSPI) as a ROS 2 service:
    simulator nodes (GridWorld, PST, helicopter hover), a learner node, MCAP recording,
    replay and offline learning.
  </description>
  <maintainer email="maintainers@marl-ros.org">marl_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- the compiled fast path (marl_ros/core/fast); requirements.txt pins numba and its llvmlite,
       and the fast path runs only where its bindings give numpy's bits (else the Python path) -->
  <exec_depend>python3-numba</exec_depend>
  <!-- mcap and mcap-ros2-support (with zstandard and lz4) and threadpoolctl have no rosdep
       key in rosdistro; they are installed from PyPI by requirements.txt (`make venv`). -->
  <!-- Optional, for the Gymnasium and PettingZoo adapters (marl_ros.gym, `pip install
       'marl_ros[gym]'`): gymnasium and pettingzoo, from PyPI (requirements.txt pins them). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
