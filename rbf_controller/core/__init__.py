"""The pure numerical core, no rclpy: kernels, estimator, control law, models, configs, trajectories, metrics."""
