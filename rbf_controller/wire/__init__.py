"""Hand-written readers of the hot messages' plain CDR (JointState, Float64MultiArray layout, JointTrajectory); no rclpy."""
