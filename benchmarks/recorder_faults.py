"""Benchmark: what the `recorder` executable does when its disk fills, and what a SIGKILL loses.

    .venv/bin/python benchmarks/recorder_faults.py                      # both sections
    .venv/bin/python benchmarks/recorder_faults.py --sections kill --kills 10 --flush-interval 0.5

Prints figures, asserting nothing (the tests in test/test_recorder.py assert the bounds). Runs as
root (it mounts a tmpfs for the full disk); ROS domains: its row of test/ros_helpers.DOMAINS, discovery on localhost.

Sections:
- `enospc`: the recorder writes into a 3 MiB tmpfs while this process sends 16 KiB
  Float64MultiArray messages at about 1 kHz until the recorder stops by itself: its exit code,
  its error lines, what the bag folder holds, and whether the file and metadata.yaml open and
  agree (messages read back, summary statistics, metadata.yaml count).
- `kill`: controller states (the controller's 500 Hz, one step per message, about 300 bytes,
  so a 1 MiB chunk would take about 7 s to fill) sent for a random 3-5 s, then the recorder
  is killed with SIGKILL; the unfinished bag is read with `bags.reader.read_controller_state`.
  Loss per kill: the time from the newest message kept to the kill [s], and the messages sent
  but not in the file. Min, median and max over --kills kills at --flush-interval.
"""

from __future__ import annotations

import argparse
import itertools
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "test"))  # ros_helpers (why there: its docstring)
from ros_helpers import DiskUnavailable, domains_of, ros_env, small_disk  # noqa: E402

DOMAINS = itertools.cycle(domains_of(__file__))  # this benchmark's row of ros_helpers.DOMAINS
RECORDER = Path(sys.executable).parent / "recorder"
TIMEOUT = 30.0  # [s] longest wait for the recorder


def sender(domain: int, topic: str, message_type):
    """(context, node, reliable keep-last-100 publisher of `message_type` on `topic`)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("fault_sender", context=context)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
    return context, node, node.create_publisher(message_type, topic, qos)


def wait_for_subscriber(publisher, process) -> None:
    deadline = time.monotonic() + TIMEOUT
    while publisher.get_subscription_count() == 0:
        if process.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"the recorder never subscribed: {process.communicate()[1]}")
        time.sleep(0.01)


def close(context, node) -> None:
    import rclpy

    node.destroy_node()
    rclpy.try_shutdown(context=context)


def enospc(work: Path) -> None:
    try:
        with small_disk(work / "disk", "3m") as disk:
            fill(disk)
    except DiskUnavailable as error:
        raise SystemExit(str(error)) from None


def fill(disk: Path) -> None:
    """The recorder writing into `disk` until it stops by itself: what it says and leaves."""
    import yaml
    from mcap.reader import make_reader
    from std_msgs.msg import Float64MultiArray

    domain = next(DOMAINS)
    context, node, publisher = sender(domain, "joint_pwm_cmd", Float64MultiArray)
    command = [str(RECORDER), "--ros-args", "-p", "topics:=[joint_pwm_cmd]",
               "-p", "types:=[std_msgs/msg/Float64MultiArray]", "-p", f"output:={disk / 'bag'}"]
    process = subprocess.Popen(command, env=ros_env(domain), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_for_subscriber(publisher, process)
        message = Float64MultiArray(data=[float(i) for i in range(2000)])
        sent, started = 0, time.monotonic()
        while process.poll() is None and time.monotonic() < started + TIMEOUT:
            message.data[0] = float(sent)
            publisher.publish(message)
            sent += 1
            time.sleep(0.001)
        _out, log = process.communicate(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        close(context, node)
    print(f"enospc: 3 MiB tmpfs, {sent} messages of 16 KiB sent; recorder exit code {process.returncode}")
    for line in log.splitlines():
        if not line.startswith("[INFO]") or "stopping" in line:
            print(f"  log: {line}")
    folder = disk / "bag"
    for path in sorted(folder.iterdir()):
        print(f"  {path.name}: {path.stat().st_size} bytes")
    mcap_path = folder / "bag_0.mcap"
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        read_back = sum(1 for _ in reader.iter_messages(log_time_order=False))
    in_summary = summary.statistics.message_count if summary is not None else "no summary"
    in_metadata = "no metadata.yaml"
    if (folder / "metadata.yaml").exists():
        in_metadata = yaml.safe_load((folder / "metadata.yaml").read_text())[
            "rosbag2_bagfile_information"]["message_count"]
    print(f"  messages read back {read_back}; summary statistics {in_summary}; metadata.yaml {in_metadata}")


def one_kill(work: Path, index: int, flush_interval: float, rate: float) -> tuple[float, int, int]:
    """(loss [s], messages sent, messages kept) of one recorder killed mid-stream."""
    from rbf_controller.bags.reader import read_controller_state
    from rbf_controller.nodes.controller import state_message
    from rbf_controller.core.state_layout import STATE_FIELDS

    domain = next(DOMAINS)
    message = state_message(["shoulder_joint"], 1)
    context, node, publisher = sender(domain, "controller_state", type(message))
    output = work / f"killed_{index}"
    command = [str(RECORDER), "--ros-args", "-p", "topics:=[controller_state]",
               "-p", "types:=[std_msgs/msg/Float64MultiArray]", "-p", f"output:={output}",
               "-p", f"flush_interval:={flush_interval}"]
    process = subprocess.Popen(command, env=ros_env(domain), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_for_subscriber(publisher, process)
        stamp, position = STATE_FIELDS.index("stamp"), STATE_FIELDS.index("position")
        duration = random.uniform(3.0, 5.0)
        start = time.monotonic()
        sent = 0
        while (due := start + sent / rate) < start + duration:
            time.sleep(max(0.0, due - time.monotonic()))
            message.data[stamp] = time.monotonic()
            message.data[position] = float(sent)
            publisher.publish(message)
            sent += 1
        killed_at = time.monotonic()
        process.send_signal(signal.SIGKILL)
        process.wait(TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
        process.communicate()
        close(context, node)
    series = read_controller_state(output)
    return killed_at - float(series["stamp"][-1]), sent, len(series)


def kills(work: Path, count: int, flush_interval: float, rate: float) -> None:
    print(f"kill: {count} SIGKILLs at flush_interval {flush_interval:g} s, controller states at {rate:g} Hz")
    losses, lost_counts = [], []
    for index in range(count):
        loss, sent, kept = one_kill(work, index, flush_interval, rate)
        losses.append(loss)
        lost_counts.append(sent - kept)
        print(f"  kill {index + 1} after {sent / rate:.2f} s: {sent} sent, {kept} kept, {sent - kept} lost; "
              f"newest kept sent {loss:.3f} s before the kill")
    for name, values, unit in (("loss", losses, "s"), ("messages lost", lost_counts, "")):
        print(f"  {name}: min {min(values):.3g}{unit}, median {statistics.median(values):.3g}{unit}, "
              f"max {max(values):.3g}{unit}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sections", default="enospc,kill", help="comma-separated: enospc, kill")
    parser.add_argument("--kills", type=int, default=7, help="SIGKILLs in the kill section (default 7)")
    parser.add_argument("--flush-interval", type=float, default=1.0, help="recorder flush_interval [s] (default 1)")
    parser.add_argument("--rate", type=float, default=500.0, help="controller states per second (default 500)")
    args = parser.parse_args()
    sections = {name.strip() for name in args.sections.split(",") if name.strip()}
    with tempfile.TemporaryDirectory(prefix="recorder_faults_") as work:
        if "enospc" in sections:
            enospc(Path(work))
        if "kill" in sections:
            kills(Path(work), args.kills, args.flush_interval, args.rate)


if __name__ == "__main__":
    main()
