<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>manip_observer</name>
  <version>0.1.0</version>
  <description>
    Joint-velocity estimation for position-only arms (potentiometers): the reduced-order
    observer of the paper "A Reduced Order Observer for Underwater Manipulators Using
    Potentiometers for Position Measurements", its filtered-differentiation baseline, a
    computed-torque controller, a simulated arm, bag recording and replay.
  </description>
  <maintainer email="maintainers@manip-observer.org">manip_observer maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>pinocchio</exec_depend>
  <!-- Without a rosdep key, installed from PyPI (requirements.txt): rosbags (bag files
       without rosbag2), example-robot-data (the UR5 and Panda URDFs of the studies). -->
  <!-- Optional, without a rosdep key: dask and distributed from PyPI (setup.py's 'cluster'
       extra, pip install 'dask[distributed]'), for the cluster option of run_experiment
       and replay_bag only. -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
