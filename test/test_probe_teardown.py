"""The test probe (ros_helpers.Probe) is created and torn down 50 times under CPU load beside a
live node, in a child process, so that a crash in the teardown fails this test instead of
ending the test run. Why a probe is closed before its peers stop: ros_helpers.Probe."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from ros_helpers import NodeProcess, domains_of, ros_env

DOMAIN = domains_of(__file__)
ROUNDS = 50
HERE = Path(__file__).resolve().parent

ROUNDS_SCRIPT = """
import faulthandler, sys, time
faulthandler.enable()
sys.path.insert(0, {here!r})
from ros_helpers import Probe, wait_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

started = time.monotonic()
for round_ in range({rounds}):
    with Probe({domain}, name="teardown_probe") as probe:
        states = probe.record(JointState, "joint_states")
        echo = probe.record(Float64MultiArray, "teardown_echo")
        publisher = probe.publisher(Float64MultiArray, "teardown_echo")
        wait_until(lambda: publisher.get_subscription_count() > 0, 10.0, "the probe's own subscription")
        publisher.publish(Float64MultiArray(data=[float(round_)]))
        wait_until(lambda: len(echo) > 0, 10.0, "the probe's own message")
    assert not probe._thread.is_alive(), "close() returned with the spin thread running"
    print(f"round {{round_ + 1}}: {{len(states)}} joint states, {{time.monotonic() - started:.1f}} s", flush=True)
"""


def test_a_probe_is_created_and_torn_down_50_times_under_load(tmp_path):
    """Each round: a Probe recording the plant's joint_states and its own topic, one message
    through it, then close(): the spin thread is joined before the node is destroyed, and no
    round crashes (a segfault is exit code -11 here), with two busy processes on the CPUs."""
    domain = DOMAIN[0]
    parent = os.getpid()
    busy = [subprocess.Popen([sys.executable, "-c", f"import os\nwhile os.getppid() == {parent}: pass"])
            for _ in range(2)]
    try:
        with NodeProcess("plant", domain, tmp_path) as plant:
            script = ROUNDS_SCRIPT.format(here=str(HERE), rounds=ROUNDS, domain=domain)
            result = subprocess.run([sys.executable, "-c", script], env=ros_env(domain), capture_output=True,
                                    text=True, timeout=120)
            assert plant.alive(), plant.output()
    finally:
        for process in busy:
            process.kill()
            process.wait()
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-4000:]
    assert f"round {ROUNDS}:" in result.stdout, output[-4000:]
