"""What touches rclpy for every node: the spin loop, parameters from tables, QoS profiles, real-time options."""
