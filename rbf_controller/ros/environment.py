"""What a ROS process's environment must hold before rclpy starts: a usable ROS_DOMAIN_ID, and
the Fast DDS profile a node or the study brings. No rclpy import: the study imports it too.

Fast DDS maps domain d to UDP port 7400 + 250 d + offsets (the RTPS default port mapping), which
stays below 65536 only for d <= 232; above that, rclpy fails with a Fast DDS error line that
says nothing about the variable. Every executable that starts ROS refuses such a value itself,
in one line that gives the valid range and the ranges this package uses (`ros.runner.run` for
the nodes, `experiment` for its trials' domains).

A profile file is Fast DDS's XML configuration (config/fastdds_*.xml: the recorder's transport,
the study's discovery); it is given to a process by environment variable, and never over the
user's own choice.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping

DOMAIN_ID_MAX = 232  # the largest domain id whose ports fit in 16 bits (Fast DDS, RTPS port mapping)
STUDY_DOMAIN_BASE = 100  # experiment through the nodes: trial i runs in domain --domain-base + i
# The ROS domains the tests and benchmarks use, each file its own range (test/ros_helpers.DOMAINS;
# test_ros_domains checks they lie inside).
TEST_DOMAINS = (1, 199)


def domain_ids_used() -> str:
    """What the study and the tests use, for a refusal's text."""
    return (f"the study's trials use {STUDY_DOMAIN_BASE} + trial index (experiment --domain-base), "
            f"the tests and benchmarks {TEST_DOMAINS[0]}-{TEST_DOMAINS[1]}, each file its own range")


def domain_id_refusal(environ: Mapping[str, str] = os.environ) -> str | None:
    """Why `environ`'s ROS_DOMAIN_ID cannot be used (one line), or None if it can (unset or
    empty: rcl's default, 0)."""
    text = environ.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return None
    if text.isdigit() and int(text) <= DOMAIN_ID_MAX:
        return None
    return (f"ROS_DOMAIN_ID={text} is not a domain id: use an integer in 0-{DOMAIN_ID_MAX} "
            f"({domain_ids_used()})")


def domain_range_refusal(first: int, count: int) -> str | None:
    """Why domains first .. first + count - 1 cannot all be used (one line), or None."""
    last = first + count - 1
    if 0 <= first and last <= DOMAIN_ID_MAX:
        return None
    return (f"--domain-base {first} gives {count} trial(s) the domains {first}-{last}; they must lie in "
            f"0-{DOMAIN_ID_MAX} ({domain_ids_used()})")


# The environment variables naming Fast DDS's XML profile file (Fast DDS 2.x reads the first,
# 3.x the second): a process that brings its own profile sets both, unless the user set either.
FASTDDS_PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def use_default_fastdds_profile(environ: MutableMapping[str, str], profile: str) -> None:
    """Make the file `profile` Fast DDS's profile in `environ` (before the process it is for
    creates its first participant), unless one of FASTDDS_PROFILE_VARIABLES names one already."""
    if not any(environ.get(name) for name in FASTDDS_PROFILE_VARIABLES):
        environ.update({name: profile for name in FASTDDS_PROFILE_VARIABLES})
