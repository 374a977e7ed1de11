"""The tables, figures and report of a set of trials (Markdown and HTML); no ROS, no study pipeline."""
