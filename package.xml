<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rbf_controller</name>
  <version>0.1.0</version>
  <description>
    Trajectory tracking for a robot joint by feedback linearization plus an online RBF neural
    estimator of the model error, with the activation kernel (gaussian, laplacian, imq, none)
    chosen by a ROS parameter; a simulated Quanser QArm joint; and the kernel study of the source
    paper, offline and through ROS 2 nodes.
  </description>
  <maintainer email="rbf_controller@example.com">rbf_controller maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- the offline study's compiled closed loop (rbf_controller/study/compiled_loop.py) -->
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-markdown</exec_depend>
  <!-- bag writing and reading: the `mcap` library from PyPI (requirements.txt installs it) -->
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>pinocchio</exec_depend>
  <exec_depend>mujoco</exec_depend>
  <exec_depend>python3-optuna</exec_depend>
  <exec_depend>python3-psycopg2</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- the tests check the decoder against mcap-ros2-support's (PyPI) -->
  <test_depend>python3-mcap-ros2-support</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
