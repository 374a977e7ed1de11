"""Benchmark: what the `recorder` executable does when its disk fills, what a SIGKILL loses, and
what a stalled recorder loses.

    .venv/bin/python benchmarks/recorder_faults.py                      # enospc and kill
    .venv/bin/python benchmarks/recorder_faults.py --sections kill --kills 10 --flush-interval 0.5
    .venv/bin/python benchmarks/recorder_faults.py --stall              # the stall section alone
    .venv/bin/python benchmarks/recorder_faults.py --stall --stalls 300,1000 --profiles recorder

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
- `stall` (`--stall`): plant, controller, reference at 500 Hz and the recorder (joint_states,
  joint_pwm_cmd, controller_state), each its own process; the recorder is stopped with SIGSTOP
  for each of --stalls milliseconds in turn (--gap seconds apart), then everything stops
  cleanly. A probe in this process, never stopped, receives the same three topics (keep-all,
  reliable, with the writers' sequence numbers: its own count is checked gap-free). Per stall
  and topic: the messages sent during it and how many of them are not in the bag (by their
  bytes), and the recorder's own count of messages the middleware reported lost. Once per
  --profiles entry: `recorder`, the executable's own config/fastdds_recorder.xml; `default`,
  Fast DDS's defaults (an empty profile). What is kept depends on the steps a stall spans (the
  writers' buffers are counted in messages), so the rate the loop achieved is printed with them.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "test"))  # ros_helpers (why there: its docstring)
from ros_helpers import DiskUnavailable, domains_of, ros_env, small_disk  # noqa: E402

DOMAINS = itertools.cycle(domains_of(__file__))  # this benchmark's row of ros_helpers.DOMAINS
BIN = Path(sys.executable).parent
RECORDER = BIN / "recorder"
TIMEOUT = 30.0  # [s] longest wait for the recorder
STALL_TOPICS = ("joint_states", "joint_pwm_cmd", "controller_state")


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


class StallProbe:
    """A never-stopped subscriber of `STALL_TOPICS` in this process (own context, keep-all,
    reliable) on a spinning thread: per topic, (the writer's source timestamp [s, system clock],
    publication sequence number, payload bytes) of every message, in arrival order. Source
    times, not arrival times: on a loaded machine this process's Python falls behind too."""

    def __init__(self, domain: int) -> None:
        from rbf_controller.nodes.recorder import use_transport_profile

        # The recorder's big port for the probe too (read at this process's first participant),
        # so a busy moment of this process does not cost the reference its messages.
        use_transport_profile(os.environ)
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("stall_probe", context=self.context)
        self.received = {topic: [] for topic in STALL_TOPICS}
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
        for topic in STALL_TOPICS:
            kind = JointState if topic == "joint_states" else Float64MultiArray
            arrivals = self.received[topic]
            self.node.create_subscription(
                kind, topic, lambda data, info, arrivals=arrivals: arrivals.append(
                    (info["source_timestamp"] * 1e-9, info["publication_sequence_number"], data)), qos, raw=True)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def node_process(name: str, parameters: list[str], env: dict, log: Path) -> subprocess.Popen:
    command = [str(BIN / name), "--ros-args", *(a for p in parameters for a in ("-p", p))]
    return subprocess.Popen(command, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)


def wait_for_text(log: Path, text: str, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + TIMEOUT
    while text not in log.read_text():
        if process.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"no {text!r} in {log}: " + " | ".join(log.read_text().splitlines()[-3:]))
        time.sleep(0.05)


def bag_payloads(folder: Path) -> dict[str, collections.Counter]:
    """Per topic of STALL_TOPICS, how many times each payload is in the bag."""
    from mcap.reader import make_reader

    counts = {topic: collections.Counter() for topic in STALL_TOPICS}
    with open(folder / f"{folder.name}_0.mcap", "rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            topic = channel.topic.lstrip("/")
            if topic in counts:
                counts[topic][message.data] += 1
    return counts


def stall_run(work: Path, profile: str, stalls_ms: list[float], gap: float) -> None:
    """One run of the stall section with the recorder's Fast DDS profile `profile`."""
    from rbf_controller.paths import config_file
    from rbf_controller.ros.environment import FASTDDS_PROFILE_VARIABLES

    domain = next(DOMAINS)
    folder = work / f"stall_{profile}"
    folder.mkdir()
    env = dict(ros_env(domain), PYTHONUNBUFFERED="1")
    # The loop's nodes discover each other quickly (the trials' profile); the recorder gets its own
    # profile from its executable (nothing set) or Fast DDS's defaults (an empty profile).
    nodes_env = {**env, **{name: str(config_file("fastdds_discovery.xml")) for name in FASTDDS_PROFILE_VARIABLES}}
    recorder_env_ = {k: v for k, v in env.items() if k not in FASTDDS_PROFILE_VARIABLES}
    if profile == "default":
        empty = folder / "fastdds_defaults.xml"
        empty.write_text('<?xml version="1.0" encoding="UTF-8" ?>\n'
                         '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"/>\n')
        recorder_env_.update({name: str(empty) for name in FASTDDS_PROFILE_VARIABLES})
    probe = StallProbe(domain)
    processes: dict[str, subprocess.Popen] = {}
    logs = {name: folder / f"{name}.log" for name in ("recorder", "plant", "controller", "reference")}
    windows = []  # (stopped, continued) [s, system clock, as the source timestamps] per stall
    try:
        processes["recorder"] = node_process("recorder", [f"topics:=[{','.join(STALL_TOPICS)}]",
                                                          f"output:={folder / 'bag'}"], recorder_env_, logs["recorder"])
        processes["plant"] = node_process("plant", [], nodes_env, logs["plant"])
        processes["controller"] = node_process("controller", ["kernel:=gaussian"], nodes_env, logs["controller"])
        for topic in STALL_TOPICS:
            wait_for_text(logs["recorder"], f"matched on /{topic}", processes["recorder"])
        # The reference last: the controller commands only once it has one, with the recorder there.
        processes["reference"] = node_process("reference", ["shape:=sine", f"duration:={60 + 5 * len(stalls_ms):g}"],
                                              nodes_env, logs["reference"])
        deadline = time.monotonic() + TIMEOUT
        while not probe.received["joint_pwm_cmd"]:
            if time.monotonic() > deadline:
                raise SystemExit(f"no commands within {TIMEOUT:g} s (logs in {folder})")
            time.sleep(0.05)
        time.sleep(1.0)
        started = time.time()
        for stall_ms in stalls_ms:
            stopped = time.time()
            processes["recorder"].send_signal(signal.SIGSTOP)
            time.sleep(stall_ms / 1000)
            processes["recorder"].send_signal(signal.SIGCONT)
            windows.append((stopped, time.time()))
            time.sleep(gap)
        ended = time.time()
    finally:
        for name in ("controller", "reference", "plant", "recorder"):  # the recorder last: it gets all
            process = processes.get(name)
            if process is not None:
                process.send_signal(signal.SIGCONT)
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(TIMEOUT)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        probe.close()
    in_bag = bag_payloads(folder / "bag")
    received = probe.received
    commands = [t for t, _, _ in received["joint_pwm_cmd"] if started <= t < ended]
    rate = len(commands) / (ended - started)
    closing = [line for line in logs["recorder"].read_text().splitlines() if "recorded " in line]
    print(f"stall, recorder profile {profile}: {rate:.0f} commands/s over the stalls (500 Hz loop)")
    for topic in STALL_TOPICS:
        sequences = [sequence for _, sequence, _ in received[topic]]
        if sequences != list(range(sequences[0], sequences[0] + len(sequences))):
            print(f"  {topic}: the probe itself missed messages: its figures are not a reference")
    # A message is missing from the bag when fewer copies of its bytes are in it than the probe got.
    missing = {topic: [] for topic in STALL_TOPICS}
    for topic in STALL_TOPICS:
        left = collections.Counter(in_bag[topic])
        for sent_at, _sequence, data in received[topic]:
            if left[data]:
                left[data] -= 1
            else:
                missing[topic].append(sent_at)
    print("  stall [ms] | " + " | ".join(f"{topic}: sent, lost" for topic in STALL_TOPICS))
    for stopped, continued in windows:
        # Sent while it was stopped (lost: sent from a little before, while it was waking up).
        cells = []
        for topic in STALL_TOPICS:
            sent = sum(1 for t, _, _ in received[topic] if stopped <= t < continued)
            lost = sum(1 for t in missing[topic] if stopped - 0.1 <= t < continued + 0.1)
            cells.append(f"{sent:5d}, {lost:4d}")
        print(f"  {1e3 * (continued - stopped):8.0f}   | " + " | ".join(cells))
    outside = {topic: sum(1 for t in missing[topic] if started <= t < ended and not any(
        a - 0.1 <= t < b + 0.1 for a, b in windows)) for topic in STALL_TOPICS}
    print(f"  lost outside the stalls: {outside}")
    print("  recorder: " + (closing[-1].split("]: ", 1)[-1] if closing else "(no closing line)"))


def stalls(work: Path, profiles: list[str], stalls_ms: list[float], gap: float) -> None:
    for profile in profiles:
        stall_run(work, profile, stalls_ms, gap)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sections", default="enospc,kill", help="comma-separated: enospc, kill, stall")
    parser.add_argument("--stall", action="store_true", help="the stall section alone (--sections stall)")
    parser.add_argument("--stalls", default="100,300,500,1000,2000,3000",
                        help="stall: SIGSTOP lengths [ms], comma-separated (default 100,300,500,1000,2000,3000)")
    parser.add_argument("--gap", type=float, default=2.0, help="stall: seconds between stalls (default 2)")
    parser.add_argument("--profiles", default="recorder,default",
                        help="stall: the recorder's Fast DDS profiles, comma-separated: recorder (its own), "
                             "default (Fast DDS's); default both")
    parser.add_argument("--kills", type=int, default=7, help="SIGKILLs in the kill section (default 7)")
    parser.add_argument("--flush-interval", type=float, default=1.0, help="recorder flush_interval [s] (default 1)")
    parser.add_argument("--rate", type=float, default=500.0, help="controller states per second (default 500)")
    args = parser.parse_args()
    sections = {"stall"} if args.stall else {name.strip() for name in args.sections.split(",") if name.strip()}
    with tempfile.TemporaryDirectory(prefix="recorder_faults_") as work:
        if "enospc" in sections:
            enospc(Path(work))
        if "kill" in sections:
            kills(Path(work), args.kills, args.flush_interval, args.rate)
        if "stall" in sections:
            stalls(Path(work), [p.strip() for p in args.profiles.split(",") if p.strip()],
                   [float(v) for v in args.stalls.split(",") if v.strip()], args.gap)


if __name__ == "__main__":
    main()
