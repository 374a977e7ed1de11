"""The QArm's hardware, without ROS: the HIL board session (`qarm_board`) and the driver's safety
rules (`safety`), shared by the `qarm_driver` node and the controller's hardware-clocked loop."""
