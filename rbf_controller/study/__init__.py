"""The kernel study: study files and trials, the offline closed loop, trials through the nodes, and `experiment`."""
