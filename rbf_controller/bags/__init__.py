"""Bags: reading trials out of MCAP bags, and writing rosbag2 bags as `ros2 bag record -s mcap`.

    reader       read_controller_state / read_raw_trial -> core.trace.Trace (+ BagOrigin); start here
    mcap_scan    the hand-written linear pass over MCAP records (why, and how fast: its docstring)
    layout       which files make up a bag: folder, metadata.yaml, split files; safe file opening
    compression  zstd / lz4 chunks and per-message payloads, within bounds
    errors       BagError and its kinds: one line, naming the bag
    writer       BagWriter, the recorder's streaming writer of a rosbag2 bag folder

No module here imports rclpy.
"""
