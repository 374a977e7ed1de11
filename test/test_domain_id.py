"""A ROS_DOMAIN_ID that DDS cannot use is refused by each executable in one line, exit code 2.

Fast DDS's ports fit in 16 bits for domains 0-232 only; above, rclpy fails with a Fast DDS line
that does not name the variable. The refusal comes before rclpy starts, so these tests start
no DDS participant.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rbf_controller.ros.environment import DOMAIN_ID_MAX, domain_id_refusal, domain_range_refusal

BIN = Path(sys.executable).parent


@pytest.mark.parametrize("value", ["", "0", "31", str(DOMAIN_ID_MAX)])
def test_usable_domain_ids_pass(value):
    assert domain_id_refusal({"ROS_DOMAIN_ID": value}) is None
    assert domain_id_refusal({}) is None


@pytest.mark.parametrize("value", [str(DOMAIN_ID_MAX + 1), "300", "-1", "seven"])
def test_unusable_domain_ids_are_refused_with_the_range_and_what_the_package_uses(value):
    refusal = domain_id_refusal({"ROS_DOMAIN_ID": value})
    assert f"ROS_DOMAIN_ID={value}" in refusal and f"0-{DOMAIN_ID_MAX}" in refusal
    assert "study" in refusal and "tests" in refusal


def test_a_domain_base_whose_last_trial_is_out_of_range_is_refused():
    assert domain_range_refusal(100, 12) is None
    assert domain_range_refusal(DOMAIN_ID_MAX - 11, 12) is None
    assert f"domains {DOMAIN_ID_MAX - 10}-{DOMAIN_ID_MAX + 1}" in domain_range_refusal(DOMAIN_ID_MAX - 10, 12)


UNUSABLE = str(DOMAIN_ID_MAX + 1)  # the first domain id whose ports do not fit


def _run(executable: str, *args, domain: str = UNUSABLE) -> subprocess.CompletedProcess:
    env = {**os.environ, "ROS_DOMAIN_ID": domain, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return subprocess.run([str(BIN / executable), *args], env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("executable,args", [("controller", ()), ("recorder", ("--ros-args", "-p", "topics:=[a]")),
                                             ("plant", ()), ("reference", ())])
def test_each_node_refuses_a_domain_above_232_in_one_line(executable, args):
    pytest.importorskip("rclpy")
    result = _run(executable, *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines == [f"{executable}: refusing to start: {domain_id_refusal({'ROS_DOMAIN_ID': UNUSABLE})}"]


def test_experiment_refuses_trial_domains_above_232(tmp_path):
    result = _run("experiment", "--kernels", "none", "--references", "sine", "--domain-base", UNUSABLE,
                  "--out", str(tmp_path / "out"), domain="0")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"experiment: {domain_range_refusal(DOMAIN_ID_MAX + 1, 1)}"]
    assert not (tmp_path / "out").exists()
