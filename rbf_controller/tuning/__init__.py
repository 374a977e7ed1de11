"""The ROS-free core of kernel tuning (`tune`, issue 11): the search space (`space`), scoring
candidates as lanes of the offline study's bank (`evaluate`), and plant draws and bootstrap
statistics for robustness (`robustness`). Pure numpy; the optimiser (optuna) lives in the
command, not here."""
