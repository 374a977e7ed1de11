"""The thin ROS node adapters (controller, reference, recorder) and their ROS-free parts."""
