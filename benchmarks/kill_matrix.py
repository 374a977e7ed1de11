"""Benchmark: the fault promises of the controller and the plant, killed and frozen (issue 8).

    .venv/bin/python benchmarks/kill_matrix.py                      # every scenario, 20 runs each
    .venv/bin/python benchmarks/kill_matrix.py --runs 5 --scenarios plant-kill,controller-stall

Each run starts a fresh `plant` (real time, 500 Hz, defaults) and `controller` (defaults: state
timeout 5 periods = 10 ms) as subprocesses of the venv's executables, in a ROS domain of their own
(its row of test/ros_helpers.DOMAINS in turn, discovery on this machine), from a worker process of its own (see
run_isolated). The worker's probe publishes a latched setpoint (0.2 rad on shoulder_joint) and
records joint_states, joint_pwm_cmd, /diagnostics (and controller_state for controller-stall) on
a lean wait-set loop in a thread. Every time below is the middleware's reception timestamp of a
message at the probe (system clock, so the probe's own pickup lag does not count), or the
system time just before a signal was sent. Once the loop is controlling (100 non-zero commands,
non-zero effort, then --settle s), one fault:

  plant-kill        plant SIGKILL. last JointState received -> first PWM 0 (joint_pwm_cmd all
                    zeros), and SIGKILL -> first PWM 0. Promise: PWM 0 at the state timeout,
                    10 ms after the last JointState (a one-shot alarm), plus transit.
  plant-stop        plant SIGSTOP for --freeze s, then SIGCONT: the same two latencies, and
                    SIGCONT -> first non-zero command (control resumes by itself).
  controller-kill   controller SIGKILL / SIGINT / SIGTERM. last non-zero command received ->
  controller-int    first JointState with effort 0 (the torque over the last period), and
  controller-term   signal -> effort 0. Promise: zero torque at most command_timeout = 20 ms
                    after the last command, visible one period (2 ms) later; on SIGINT/SIGTERM
                    the controller sends a last PWM 0 itself, so sooner.
  controller-stall  controller SIGSTOP for --stall s, then SIGCONT. For every controller_state
                    row published after SIGCONT (by the writer's source timestamp): age =
                    reception time - its `stamp` field (the stamp of the JointState the step
                    computed from; the plant stamps with the wall clock), and the same at
                    publication. Promise: no command computed from a state older than the state
                    timeout (10 ms) + transit. Also counted: rows and commands published before
                    SIGSTOP that arrived only after SIGCONT, and from /diagnostics the change of
                    rejected_state_stale and state_timeouts over the stall.

Also shown: "PWM 0 in the settle window" (the controller's own PWM 0 in the --settle s before
the fault: watchdog firings caused by the machine's load, not by the fault) and "signal ->
process gone". It prints min / median / max of each figure per scenario (n: the runs that have
the figure) and the failures (a run where the awaited event never came, the loop never started,
or the worker crashed); it asserts nothing.

Figures of a run (2026-12-17, after the mid-step staleness check; 2 cores shared with other
jobs, load average 1.54 before and 1.24 / 1.47 / 1.53 after; `--runs 20`, all scenarios, 588 s;
no worker crashed):

    plant-kill: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      last JointState -> PWM 0                            11.42    11.87    12.55   20  10 ms + transit
      signal -> PWM 0                                      9.79    10.95    15.38   20  <= 10 ms + transit
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      non-zero commands after PWM 0 (count)                0.00     0.00     0.00   20
      plant-stop run 1/20: last JointState -> PWM 0 11.96, signal -> PWM 0 11.68
      plant-stop run 2/20: last JointState -> PWM 0 11.20, signal -> PWM 0 10.73
      plant-stop run 3/20: last JointState -> PWM 0 12.32, signal -> PWM 0 11.21
      plant-stop run 4/20: last JointState -> PWM 0 11.95, signal -> PWM 0 10.48
      plant-stop run 5/20: last JointState -> PWM 0 11.96, signal -> PWM 0 11.35
      plant-stop run 6/20: last JointState -> PWM 0 11.59, signal -> PWM 0 10.89
      plant-stop run 7/20: last JointState -> PWM 0 11.47, signal -> PWM 0 10.01
      plant-stop run 8/20: last JointState -> PWM 0 11.79, signal -> PWM 0 10.15
      plant-stop run 9/20: last JointState -> PWM 0 12.00, signal -> PWM 0 10.19
      plant-stop run 10/20: last JointState -> PWM 0 11.40, signal -> PWM 0 10.85
      plant-stop run 11/20: last JointState -> PWM 0 11.52, signal -> PWM 0 11.33
      plant-stop run 12/20: last JointState -> PWM 0 11.88, signal -> PWM 0 10.50
      plant-stop run 13/20: last JointState -> PWM 0 11.35, signal -> PWM 0 10.32
      plant-stop run 14/20: last JointState -> PWM 0 11.77, signal -> PWM 0 10.00
      plant-stop run 15/20: last JointState -> PWM 0 11.60, signal -> PWM 0 10.34
      plant-stop run 16/20: last JointState -> PWM 0 11.49, signal -> PWM 0 10.42
      plant-stop run 17/20: last JointState -> PWM 0 11.54, signal -> PWM 0 10.72
      plant-stop run 18/20: last JointState -> PWM 0 11.37, signal -> PWM 0 10.28
      plant-stop run 19/20: last JointState -> PWM 0 11.59, signal -> PWM 0 10.98
      plant-stop run 20/20: last JointState -> PWM 0 11.98, signal -> PWM 0 11.11

    plant-stop: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      last JointState -> PWM 0                            11.20    11.59    12.32   20  10 ms + transit
      signal -> PWM 0                                     10.00    10.61    11.68   20  <= 10 ms + transit
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      non-zero commands after PWM 0 (count)                0.00     0.00     0.00   20
      PWM 0 during the freeze (count)                    117.00   117.00   118.00   20
      SIGCONT -> non-zero command                          2.60     5.05     6.83   20
      first JointState after SIGCONT -> non-zero cmd       0.02     0.84     2.42   20
      controller-kill run 1/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 24.61
      controller-kill run 2/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 24.81
      controller-kill run 3/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.76
      controller-kill run 4/20: PWM 0 in the settle window (count) 5.00, last non-zero cmd -> effort 0 21.10
      controller-kill run 5/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 21.18
      controller-kill run 6/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.72
      controller-kill run 7/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.10
      controller-kill run 8/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.76
      controller-kill run 9/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 21.04
      controller-kill run 10/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.45
      controller-kill run 11/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 21.18
      controller-kill run 12/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.84
      controller-kill run 13/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.96
      controller-kill run 14/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.99
      controller-kill run 15/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 21.00
      controller-kill run 16/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.62
      controller-kill run 17/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.86
      controller-kill run 18/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.83
      controller-kill run 19/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.27
      controller-kill run 20/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 20.48

    controller-kill: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      PWM 0 in the settle window (count)                   0.00     0.00     5.00   20
      last non-zero cmd -> effort 0                       20.10    20.85    24.81   20  <= 20 + 2 ms + transit
      signal -> effort 0                                  17.39    20.27    24.64   20
      signal -> process gone                               8.26    11.78    33.40   20
      controller-int run 1/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.36
      controller-int run 2/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.43
      controller-int run 3/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.00
      controller-int run 4/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.71
      controller-int run 5/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.67
      controller-int run 6/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.01
      controller-int run 7/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.04
      controller-int run 8/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.64
      controller-int run 9/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.49
      controller-int run 10/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.55
      controller-int run 11/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.69
      controller-int run 12/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.56
      controller-int run 13/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.56
      controller-int run 14/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.23
      controller-int run 15/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.44
      controller-int run 16/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.22
      controller-int run 17/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.18
      controller-int run 18/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.49
      controller-int run 19/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.20
      controller-int run 20/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.45

    controller-int: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      last non-zero cmd -> effort 0                        1.00     1.49     3.56   20  <= 20 + 2 ms + transit
      signal -> effort 0                                   1.10     2.44     4.20   20
      signal -> process gone                             137.50   641.46   653.24   20
      controller-term run 1/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.66
      controller-term run 2/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.50
      controller-term run 3/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 4.47
      controller-term run 4/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.17
      controller-term run 5/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.09
      controller-term run 6/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.50
      controller-term run 7/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.46
      controller-term run 8/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.35
      controller-term run 9/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.63
      controller-term run 10/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.88
      controller-term run 11/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.63
      controller-term run 12/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.64
      controller-term run 13/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.42
      controller-term run 14/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.04
      controller-term run 15/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 3.37
      controller-term run 16/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.46
      controller-term run 17/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 0.86
      controller-term run 18/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 2.33
      controller-term run 19/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 1.22
      controller-term run 20/20: PWM 0 in the settle window (count) 0.00, last non-zero cmd -> effort 0 0.55

    controller-term: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      last non-zero cmd -> effort 0                        0.55     1.48     4.47   20  <= 20 + 2 ms + transit
      signal -> effort 0                                   0.60     2.37     8.21   20
      signal -> process gone                             139.88   642.77   655.82   20
      controller-stall run 1/20: max age of a computed state [ms] 4.52,   the same at its publication [ms] 4.41
      controller-stall run 2/20: max age of a computed state [ms] 5.11,   the same at its publication [ms] 2.70
      controller-stall run 3/20: max age of a computed state [ms] 7.14,   the same at its publication [ms] 6.17
      controller-stall run 4/20: max age of a computed state [ms] 405.28,   the same at its publication [ms] 403.15
      controller-stall run 5/20: max age of a computed state [ms] 4.68,   the same at its publication [ms] 4.26
      controller-stall run 6/20: max age of a computed state [ms] 15.01,   the same at its publication [ms] 12.51
      controller-stall run 7/20: max age of a computed state [ms] 9.66,   the same at its publication [ms] 6.94
      controller-stall run 8/20: max age of a computed state [ms] 13.58,   the same at its publication [ms] 12.40
      controller-stall run 9/20: max age of a computed state [ms] 9.30,   the same at its publication [ms] 9.18
      controller-stall run 10/20: max age of a computed state [ms] 7.24,   the same at its publication [ms] 7.02
      controller-stall run 11/20: max age of a computed state [ms] 6.71,   the same at its publication [ms] 6.33
      controller-stall run 12/20: max age of a computed state [ms] 7.69,   the same at its publication [ms] 7.62
      controller-stall run 13/20: max age of a computed state [ms] 4.66,   the same at its publication [ms] 3.88
      controller-stall run 14/20: max age of a computed state [ms] 10.69,   the same at its publication [ms] 7.72
      controller-stall run 15/20: max age of a computed state [ms] 5.96,   the same at its publication [ms] 5.86
      controller-stall run 16/20: max age of a computed state [ms] 4.76,   the same at its publication [ms] 4.37
      controller-stall run 17/20: max age of a computed state [ms] 9.48,   the same at its publication [ms] 9.26
      controller-stall run 18/20: max age of a computed state [ms] 5.51,   the same at its publication [ms] 5.09
      controller-stall run 19/20: max age of a computed state [ms] 12.68,   the same at its publication [ms] 3.98
      controller-stall run 20/20: max age of a computed state [ms] 5.30,   the same at its publication [ms] 3.17

    controller-stall: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      max age of a computed state [ms]                     4.52     7.19   405.28   20  <= 10 ms + transit
        the same at its publication [ms]                   2.70     6.25   403.15   20
      median age [ms]                                      1.07     1.26     1.60   20
      age of the first row computed after CONT [ms]        1.97     4.21   405.28   20
      SIGCONT -> first computed row                        1.92     6.17    14.95   20
      rows older than 10 ms (count)                        0.00     0.00     2.00   20
      rows sent before STOP, received after CONT           0.00     0.00     0.00   20
      max age of a computed command at its publication [ms]     2.46     5.43    11.62   20
      cmds sent before STOP, received after CONT           0.00     0.00     0.00   20
      rejected_state_stale (count)                         0.00     1.00     3.00   20
      state_timeouts (count)                               0.00     1.00     4.00   20

    === summary (588 s; load average after: 1.24 1.47 1.53) ===

    plant-kill: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      last JointState -> PWM 0                            11.42    11.87    12.55   20  10 ms + transit
      signal -> PWM 0                                      9.79    10.95    15.38   20  <= 10 ms + transit
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      non-zero commands after PWM 0 (count)                0.00     0.00     0.00   20

    plant-stop: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      last JointState -> PWM 0                            11.20    11.59    12.32   20  10 ms + transit
      signal -> PWM 0                                     10.00    10.61    11.68   20  <= 10 ms + transit
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      non-zero commands after PWM 0 (count)                0.00     0.00     0.00   20
      PWM 0 during the freeze (count)                    117.00   117.00   118.00   20
      SIGCONT -> non-zero command                          2.60     5.05     6.83   20
      first JointState after SIGCONT -> non-zero cmd       0.02     0.84     2.42   20

    controller-kill: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      PWM 0 in the settle window (count)                   0.00     0.00     5.00   20
      last non-zero cmd -> effort 0                       20.10    20.85    24.81   20  <= 20 + 2 ms + transit
      signal -> effort 0                                  17.39    20.27    24.64   20
      signal -> process gone                               8.26    11.78    33.40   20

    controller-int: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      last non-zero cmd -> effort 0                        1.00     1.49     3.56   20  <= 20 + 2 ms + transit
      signal -> effort 0                                   1.10     2.44     4.20   20
      signal -> process gone                             137.50   641.46   653.24   20

    controller-term: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      PWM 0 in the settle window (count)                   0.00     0.00     0.00   20
      last non-zero cmd -> effort 0                        0.55     1.48     4.47   20  <= 20 + 2 ms + transit
      signal -> effort 0                                   0.60     2.37     8.21   20
      signal -> process gone                             139.88   642.77   655.82   20

    controller-stall: 20 runs, 0 failed
      figure (ms unless a count)                            min   median      max    n  promise
      max age of a computed state [ms]                     4.52     7.19   405.28   20  <= 10 ms + transit
        the same at its publication [ms]                   2.70     6.25   403.15   20
      median age [ms]                                      1.07     1.26     1.60   20
      age of the first row computed after CONT [ms]        1.97     4.21   405.28   20
      SIGCONT -> first computed row                        1.92     6.17    14.95   20
      rows older than 10 ms (count)                        0.00     0.00     2.00   20
      rows sent before STOP, received after CONT           0.00     0.00     0.00   20
      max age of a computed command at its publication [ms]     2.46     5.43    11.62   20
      cmds sent before STOP, received after CONT           0.00     0.00     0.00   20
      rejected_state_stale (count)                         0.00     1.00     3.00   20
      state_timeouts (count)                               0.00     1.00     4.00   20

Reading them: PWM 0 after a dead or frozen plant comes 11.6-11.9 ms (median) after the last
JointState, at most 12.6 ms (the promise: 15 ms); the effort is zero 20.9 ms (median) after a
SIGKILLed controller's last command, at most 24.8 ms (promise: 30 ms), and 1.5 ms after
SIGINT/SIGTERM. After a 0.4 s controller stall no published command answered a JointState older
than 11.6 ms (the state timeout plus transit); the rows "older than 10 ms" are controller_state
records of steps whose command had left before the stall (SIGSTOP between the two
publications). Before the mid-step check, 4 runs in 20 published a command from a 403-405 ms old
JointState, and before this issue's changes the backlog was answered (states up to 416 ms old).
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # ros_helpers (why there: its docstring)
import ros_helpers  # noqa: E402

BIN = Path(sys.executable).parent
JOINT = "shoulder_joint"
SETPOINT = 0.2  # [rad]
DOMAINS = tuple(ros_helpers.domains_of(__file__))  # this benchmark's row of ros_helpers.DOMAINS
CONTROLLER_STATUS = "rbf controller"
PLANT_STATUS = "simulated joint"
SCENARIOS = ("plant-kill", "plant-stop", "controller-kill", "controller-int", "controller-term", "controller-stall")
MS = 1e-6  # ns -> ms


# -- the probe ---------------------------------------------------------------------------------------

class Probe(ros_helpers.Probe):
    """The tests' probe (test/ros_helpers.py: its own context, a thread, the teardown order), served
    by a lean loop instead of the executor: the thread takes every message of its subscriptions
    from a wait set and records (reception timestamp [ns, system clock], message)."""

    def __init__(self, domain: int, with_state: bool) -> None:
        self._with_state = with_state
        super().__init__(domain, "kill_matrix_probe")

    def _prepare(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        from rbf_controller.ros.rclpy_internals import SubscriptionWaitSet, take

        self._take = take
        stream = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=500, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)
        topics = [("joint_states", JointState), ("joint_pwm_cmd", Float64MultiArray), ("/diagnostics", DiagnosticArray)]
        if self._with_state:
            topics.append(("controller_state", Float64MultiArray))
        self.records: dict[str, list] = {name: [] for name, _ in topics}  # (reception time [ns], message)
        self.sources: dict[str, list] = {name: [] for name, _ in topics}  # the publisher's timestamps [ns]
        self._subscriptions = [self.node.create_subscription(t, name, lambda *_: None, stream) for name, t in topics]
        self._names = [name for name, _ in topics]
        self._reference_pub = self.node.create_publisher(JointTrajectory, "reference", ros_helpers.latched())
        point = JointTrajectoryPoint(positions=[SETPOINT], velocities=[0.0], accelerations=[0.0])
        self._reference_pub.publish(JointTrajectory(joint_names=[JOINT], points=[point]))
        # held with the context while waiting: close() may run on another thread
        self._wait_set = SubscriptionWaitSet(len(self._subscriptions), self.context, hold_context=True)

    def _spin_once(self) -> None:
        subscriptions = self._subscriptions
        for i in self._wait_set.wait(subscriptions, int(self.SPIN_PERIOD * 1e9)):
            subscription, record = subscriptions[i], self.records[self._names[i]]
            while True:
                taken = self._take(subscription)
                if taken is None:
                    break
                message, info = taken
                record.append((info["received_timestamp"] or time.time_ns(), message))
                self.sources[self._names[i]].append(info["source_timestamp"])

    def _release(self) -> None:
        self._wait_set.destroy()


def is_zero(message) -> bool:
    return len(message.data) > 0 and all(v == 0.0 for v in message.data)


def effort(message) -> float:
    return message.effort[list(message.name).index(JOINT)]


def state_stamps(message) -> list[float]:
    """The `stamp` field of every row of a controller_state message (layout in dim[-1].label)."""
    fields = message.layout.dim[-1].label.split(",")
    width = len(fields)
    offset = fields.index("stamp")
    data = list(message.data)
    # a one-joint controller: one row per sample
    joints = message.layout.dim[-2].size if len(message.layout.dim) >= 2 else 1
    return [data[i + offset] for i in range(0, len(data), width * max(joints, 1))]


def key_values(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def statuses(probe: Probe, name_part: str) -> list[tuple[int, dict]]:
    return [(t, key_values(s)) for t, array in list(probe.records["/diagnostics"]) for s in array.status
            if name_part in s.name]


# -- one run -----------------------------------------------------------------------------------------

class Failure(Exception):
    pass


class Run:
    """A fresh plant + controller + probe; every child killed on close, whatever happened."""

    def __init__(self, domain: int, folder: Path, with_state: bool) -> None:
        self.folder = folder
        self.env = ros_helpers.ros_env(domain, folder / "ros_log")
        self.processes: dict[str, subprocess.Popen] = {}
        self.probe = Probe(domain, with_state)
        try:
            for name in ("plant", "controller"):
                with open(folder / f"{name}.log", "w") as log:
                    self.processes[name] = subprocess.Popen([str(BIN / name)], stdout=log,
                                                            stderr=subprocess.STDOUT, env=self.env)
        except BaseException:
            self.close()
            raise

    @property
    def plant(self) -> subprocess.Popen:
        return self.processes["plant"]

    @property
    def controller(self) -> subprocess.Popen:
        return self.processes["controller"]

    def log(self, name: str) -> str:
        try:
            return (self.folder / f"{name}.log").read_text()[-2000:]
        except OSError:
            return ""

    def wait_controlling(self, timeout: float, settle: float) -> None:
        deadline = time.monotonic() + timeout
        commands, states = self.probe.records["joint_pwm_cmd"], self.probe.records["joint_states"]
        while True:
            nonzero = sum(1 for _, m in commands[-200:] if not is_zero(m))
            if nonzero >= 100 and any(effort(m) != 0.0 for _, m in states[-50:]):
                break
            dead = {n: p.returncode for n, p in self.processes.items() if p.poll() is not None}
            if dead or time.monotonic() > deadline:
                raise Failure(f"loop not controlling after {timeout:g} s (exited: {dead}); "
                              f"controller log: {self.log('controller')[-400:]!r}")
            time.sleep(0.02)
        time.sleep(settle)

    def signal(self, name: str, signum: int) -> int:
        """Send `signum` to `name`; the system time just before [ns]."""
        t = time.time_ns()
        self.processes[name].send_signal(signum)
        return t

    def close(self) -> None:
        try:
            self.probe.close()  # before the nodes are killed: see test/ros_helpers.Probe
        finally:
            for process in self.processes.values():
                if process.poll() is None:
                    process.kill()  # SIGKILL ends a stopped process too
            for process in self.processes.values():
                try:
                    process.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    pass


def wait_exit(process: subprocess.Popen, timeout: float) -> int | None:
    """Poll until `process` exits; the system time it was seen gone [ns], or None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            return time.time_ns()
        time.sleep(0.002)
    return None


def first(items, condition, after: int):
    return next(((t, m) for t, m in items if t > after and condition(m)), None)


def plant_fault(run: Run, args, freeze: bool) -> dict[str, float]:
    figures = {}
    if freeze:
        t_signal = run.signal("plant", signal.SIGSTOP)
        time.sleep(args.freeze)
        t_cont = run.signal("plant", signal.SIGCONT)
        time.sleep(args.observe)
    else:
        t_signal = run.signal("plant", signal.SIGKILL)
        run.plant.wait(timeout=5.0)
        time.sleep(args.observe)
        t_cont = time.time_ns()
    states, commands = list(run.probe.records["joint_states"]), list(run.probe.records["joint_pwm_cmd"])
    before = [t for t, _ in states if t < t_cont]
    if not before:
        raise Failure("no JointState before the fault")
    last_state = before[-1]
    zero = first(commands, is_zero, last_state)
    if zero is None or zero[0] > t_cont:
        raise Failure("no PWM 0 after the last JointState" + (" before SIGCONT" if freeze else ""))
    figures["last JointState -> PWM 0"] = (zero[0] - last_state) * MS
    figures["signal -> PWM 0"] = (zero[0] - t_signal) * MS
    figures["PWM 0 in the settle window (count)"] = float(
        sum(1 for t, m in commands if t_signal - args.settle * 1e9 < t < t_signal and is_zero(m)))
    figures["non-zero commands after PWM 0 (count)"] = float(
        sum(1 for t, m in commands if zero[0] < t < t_cont and not is_zero(m)))
    if freeze:
        figures["PWM 0 during the freeze (count)"] = float(
            sum(1 for t, m in commands if last_state < t < t_cont and is_zero(m)))
        resumed = first(commands, lambda m: not is_zero(m), t_cont)
        if resumed is None:
            raise Failure(f"no non-zero command within {args.observe:g} s after SIGCONT")
        figures["SIGCONT -> non-zero command"] = (resumed[0] - t_cont) * MS
        state_back = first(states, lambda m: True, t_cont)
        if state_back is not None and state_back[0] <= resumed[0]:
            figures["first JointState after SIGCONT -> non-zero cmd"] = (resumed[0] - state_back[0]) * MS
    return figures


def controller_stop(run: Run, args, signum: int) -> dict[str, float]:
    figures = {}
    t_signal = run.signal("controller", signum)
    exited = wait_exit(run.controller, 2.0)
    time.sleep(max(0.0, args.observe - (time.time_ns() - t_signal) * 1e-9))
    states, commands = list(run.probe.records["joint_states"]), list(run.probe.records["joint_pwm_cmd"])
    figures["PWM 0 in the settle window (count)"] = float(
        sum(1 for t, m in commands if t_signal - args.settle * 1e9 < t < t_signal and is_zero(m)))
    # the zero effort that lasts: the first JointState after the last one with a non-zero effort
    pushing = [t for t, m in states if effort(m) != 0.0]
    zero = first(states, lambda m: effort(m) == 0.0, pushing[-1] if pushing else 0)
    if zero is None:
        raise Failure("the plant's effort never went to 0 (and stayed there)")
    nonzero = [t for t, m in commands if t < zero[0] and not is_zero(m)]
    if not nonzero:
        raise Failure("no non-zero command at all")
    figures["last non-zero cmd -> effort 0"] = (zero[0] - nonzero[-1]) * MS
    figures["signal -> effort 0"] = (zero[0] - t_signal) * MS
    if exited is not None:
        figures["signal -> process gone"] = (exited - t_signal) * MS
    if signum != signal.SIGKILL:
        code = run.controller.returncode
        if code != 0:
            raise Failure(f"controller exit code {code} on {signal.Signals(signum).name}")
        if not commands or not is_zero(commands[-1][1]):
            raise Failure("the controller's last command was not PWM 0")
    return figures


def controller_stall(run: Run, args) -> dict[str, float]:
    figures = {}
    before = statuses(run.probe, CONTROLLER_STATUS)
    stale_before = int(before[-1][1].get("rejected_state_stale", "0")) if before else 0
    timeouts_before = int(before[-1][1].get("state_timeouts", "0")) if before else 0
    t_stop = run.signal("controller", signal.SIGSTOP)
    time.sleep(args.stall)
    t_cont = run.signal("controller", signal.SIGCONT)
    time.sleep(args.observe)
    # the counters: a status published at least 0.3 s after SIGCONT (the node publishes once a second)
    deadline = time.monotonic() + 1.5
    after = []
    while time.monotonic() < deadline:
        after = [(t, kv) for t, kv in statuses(run.probe, CONTROLLER_STATUS) if t > t_cont + 300_000_000]
        if after:
            break
        time.sleep(0.02)
    records = list(zip(run.probe.records["controller_state"], run.probe.sources["controller_state"]))
    # rows computed after the stall: published (the writer's source timestamp) after SIGCONT
    rows = [(t, source, stamp) for (t, m), source in records if source >= t_cont for stamp in state_stamps(m)]
    if not rows:
        raise Failure("no controller_state published after SIGCONT")
    ages = [t * 1e-9 - stamp for t, _, stamp in rows]
    published = [source * 1e-9 - stamp for _, source, stamp in rows]
    figures["max age of a computed state [ms]"] = max(ages) * 1e3
    figures["  the same at its publication [ms]"] = max(published) * 1e3
    figures["median age [ms]"] = statistics.median(ages) * 1e3
    figures["age of the first row computed after CONT [ms]"] = ages[0] * 1e3
    figures["SIGCONT -> first computed row"] = (rows[0][0] - t_cont) * MS
    figures["rows older than 10 ms (count)"] = float(sum(1 for a in ages if a > 0.010))
    # rows published before SIGSTOP that reached the probe only after SIGCONT (the controller's
    # middleware threads were stopped too), and the same for commands: these reach the plant late
    late = [t * 1e-9 - stamp for (t, m), source in records if source < t_stop and t > t_cont
            for stamp in state_stamps(m)]
    figures["rows sent before STOP, received after CONT"] = float(len(late))
    if late:
        figures["  their age at reception [ms]"] = max(late) * 1e3
    commands = list(zip(run.probe.records["joint_pwm_cmd"], run.probe.sources["joint_pwm_cmd"]))
    # The command of a row's step is published just before the row: the newest command sent at or
    # before the row. A row can be published after a stall whose command left before it (SIGSTOP
    # between the two publications): the row is late, the command was not.
    command_sources = sorted(source for _, source in commands)
    command_ages = []
    for _, source, stamp in rows:
        index = bisect.bisect_right(command_sources, source) - 1
        if index >= 0:
            command_ages.append(command_sources[index] * 1e-9 - stamp)
    if command_ages:
        figures["max age of a computed command at its publication [ms]"] = max(command_ages) * 1e3
    figures["cmds sent before STOP, received after CONT"] = float(
        sum(1 for (t, m), source in commands if source < t_stop and t > t_cont))
    if after:
        kv = after[-1][1]
        figures["rejected_state_stale (count)"] = float(int(kv.get("rejected_state_stale", "0")) - stale_before)
        figures["state_timeouts (count)"] = float(int(kv.get("state_timeouts", "0")) - timeouts_before)
    return figures


def measure(run: Run, name: str, args) -> dict[str, float]:
    run.wait_controlling(args.start_timeout, args.settle)
    if name == "plant-kill":
        return plant_fault(run, args, freeze=False)
    if name == "plant-stop":
        return plant_fault(run, args, freeze=True)
    if name == "controller-stall":
        return controller_stall(run, args)
    signum = {"controller-kill": signal.SIGKILL, "controller-int": signal.SIGINT,
              "controller-term": signal.SIGTERM}[name]
    return controller_stop(run, args, signum)


# -- each run in a process of its own ----------------------------------------------------------------
# A run's probe is a DDS participant created and destroyed in the process; ~100 of them in one
# process ended twice in a segfault in libc (at probe shutdown or creation; the cause of the one at shutdown, a
# peer killed just before the probe's participant was deleted, is in test/ros_helpers.Probe, and Run.close now
# closes the probe first). So every run is a worker
# process in a session of its own: a crash costs one run, and whatever it left behind (its plant
# and controller) is killed with its process group.

RESULT = "KILL_MATRIX_RESULT "


def worker(args) -> None:
    """One run; its result is printed before the teardown, so a crash there loses no figures."""
    name, domain, folder = args.worker
    run = None
    try:
        run = Run(int(domain), Path(folder), with_state=(name == "controller-stall"))
        result = {"figures": measure(run, name, args)}
    except Exception as error:  # noqa: BLE001 (a run that breaks is a failure; the next run goes on)
        result = {"failure": str(error) if isinstance(error, Failure) else f"{type(error).__name__}: {error}"}
    finally:
        if "result" in locals():
            print(RESULT + json.dumps(result), flush=True)
        if run is not None:
            run.close()


def run_isolated(name: str, args, domain: int, folder: Path) -> tuple[dict | None, str | None]:
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", name, str(domain), str(folder)]
    for option in ("settle", "observe", "freeze", "stall", "start_timeout"):
        command += [f"--{option.replace('_', '-')}", str(getattr(args, option))]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    try:
        output, _ = process.communicate(timeout=args.start_timeout + 30.0)
    except subprocess.TimeoutExpired:
        output = ""
    finally:
        try:
            os.killpg(process.pid, signal.SIGKILL)  # the worker's own group: its plant and controller
        except (ProcessLookupError, PermissionError):
            pass
        process.wait()
    (folder / "worker.log").write_text(output)
    for line in output.splitlines():
        if line.startswith(RESULT):
            result = json.loads(line[len(RESULT):])
            figures = result.get("figures")
            if figures is not None:
                figures["worker crashed at teardown (count)"] = float(process.returncode not in (0, None))
            return figures, result.get("failure")
    return None, f"worker exited with {process.returncode} without a result"


# -- the table ---------------------------------------------------------------------------------------

PROMISES = {
    "last JointState -> PWM 0": "10 ms + transit",
    "signal -> PWM 0": "<= 10 ms + transit",
    "last non-zero cmd -> effort 0": "<= 20 + 2 ms + transit",
    "max age of a computed state [ms]": "<= 10 ms + transit",
}


def describe(values: list[float]) -> str:
    if not values:
        return f"{'n/a':>8s} {'':>8s} {'':>8s}"
    return f"{min(values):8.2f} {statistics.median(values):8.2f} {max(values):8.2f}"


def print_table(name: str, results: list[dict], failures: list[str]) -> None:
    print(f"\n{name}: {len(results) + len(failures)} runs, {len(failures)} failed")
    keys: list[str] = []
    for figures in results:
        keys += [k for k in figures if k not in keys]
    print(f"  {'figure (ms unless a count)':48s} {'min':>8s} {'median':>8s} {'max':>8s}  {'n':>3s}  promise")
    for key in keys:
        values = [f[key] for f in results if key in f]
        print(f"  {key:48s} {describe(values)}  {len(values):3d}  {PROMISES.get(key, '')}".rstrip())
    for failure in failures:
        print(f"  failure: {failure}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=20, help="runs per scenario (default 20)")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS),
                        help=f"comma-separated, of: {', '.join(SCENARIOS)} (default: all)")
    parser.add_argument("--domains", default=",".join(map(str, DOMAINS)),
                        help=f"ROS_DOMAIN_IDs used in turn (default {DOMAINS[0]}-{DOMAINS[-1]})")
    parser.add_argument("--settle", type=float, default=0.3, help="[s] of control before the fault")
    parser.add_argument("--observe", type=float, default=0.5, help="[s] observed after the fault (or SIGCONT)")
    parser.add_argument("--freeze", type=float, default=0.3, help="[s] the plant stays SIGSTOPped")
    parser.add_argument("--stall", type=float, default=0.4, help="[s] the controller stays SIGSTOPped")
    parser.add_argument("--start-timeout", type=float, default=20.0, help="[s] for the loop to start controlling")
    parser.add_argument("--out", type=Path, default=None, help="folder for the node logs (default: a temp dir)")
    parser.add_argument("--worker", nargs=3, metavar=("SCENARIO", "DOMAIN", "FOLDER"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenarios {unknown}; choose from {', '.join(SCENARIOS)}")
    domains = [int(d) for d in args.domains.split(",")]
    out = args.out or Path(tempfile.mkdtemp(prefix="rbf_kill_matrix_"))

    print(f"kill matrix: {args.runs} runs x {', '.join(scenarios)}; plant 500 Hz and controller defaults "
          f"(state timeout 10 ms, command_timeout 20 ms); ROS_DOMAIN_ID {domains}; logs in {out}")
    print(f"machine: {os.cpu_count()} CPUs, load average before: {' '.join(open('/proc/loadavg').read().split()[:3])}",
          flush=True)
    started = time.monotonic()
    count = 0
    tables = []
    for name in scenarios:
        results, failures = [], []
        for k in range(args.runs):
            folder = out / f"{name}-{k:02d}"
            folder.mkdir(parents=True, exist_ok=True)
            domain = domains[count % len(domains)]
            count += 1
            figures, failure = run_isolated(name, args, domain, folder)
            if figures is not None:
                results.append(figures)
                line = ", ".join(f"{key} {v:.2f}" for key, v in list(figures.items())[:2])
            else:
                failures.append(f"run {k}: {failure} (logs {folder})")
                line = failures[-1]
            print(f"  {name} run {k + 1}/{args.runs}: {line}", flush=True)
        tables.append((name, results, failures))
        print_table(name, results, failures)
    print(f"\n=== summary ({time.monotonic() - started:.0f} s; load average after: "
          f"{' '.join(open('/proc/loadavg').read().split()[:3])}) ===")
    for name, results, failures in tables:
        print_table(name, results, failures)


if __name__ == "__main__":
    main()
