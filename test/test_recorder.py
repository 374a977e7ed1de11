"""Tests of the bag writer and of the `recorder` node.

The bag writer tests are pure (no DDS): they check the format against what rosbag2 writes, using
the real rosbag2 bags in ../shared/fixtures/rosbag2 as reference. The node tests run real nodes
over real DDS, each in a ROS_DOMAIN_ID of this file's row of ros_helpers.DOMAINS with discovery kept on this machine: the
`recorder` executable and a publisher script as separate processes for the start/stop
behaviour, and recorder nodes inside the test process where the test needs to control exactly
when messages are taken.
"""

from __future__ import annotations

import array
import inspect
import itertools
import signal
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
import yaml
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from rbf_controller.bags.rosbag2_format import (
    DEFINITION_SEPARATOR,
    NO_MESSAGE_START_NS,
    QosOffer,
    message_definition,
    serialize_offered_qos_profiles,
)
from rbf_controller.bags.writer import (
    LOSS_BOUND_METADATA,
    BagWriteFailed,
    BagWriter,
    BagWriterError,
    check_flush_interval,
)

REPO = Path(__file__).resolve().parents[1]
from conftest import FIXTURES  # noqa: E402
from ros_helpers import domains_of, ros_context, ros_env, small_disk
RECORDER = Path(sys.executable).parent / "recorder"
DOMAIN_IDS = itertools.cycle(domains_of(__file__))  # this test file's share of the ROS domains
# RIHS01 hash of sensor_msgs/msg/JointState as the ROS graph reports it (Jazzy).
JOINT_STATE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
PROCESS_TIMEOUT = 20.0  # [s] longest wait for a test process; the tests take a few seconds


# ---------------------------------------------------------------------------------------------
# Messages the tests publish. The publisher script is made of these functions' source, so the
# test and the publisher build the very same messages.


def joint_state(i: int):
    """The i-th JointState of a stream; i = -1 is the end marker."""
    from sensor_msgs.msg import JointState

    message = JointState()
    if i < 0:
        message.header.frame_id = "end"
        return message
    message.header.stamp.sec = i // 500
    message.header.stamp.nanosec = (i % 500) * 2_000_000
    message.header.frame_id = f"m{i}"
    message.name = ["shoulder_joint", "elbow_joint"]
    message.position = [i * 1e-3, -i * 1e-3]
    message.velocity = [float(i), 0.5]
    message.effort = [0.25 * i, -1.0]
    return message


def nested_messages(i: int):
    """Messages of nested types: (topic, message) pairs for the i-th round."""
    from builtin_interfaces.msg import Duration
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    trajectory = JointTrajectory(joint_names=["shoulder_joint", "elbow_joint"])
    trajectory.header.frame_id = f"t{i}"
    trajectory.points = [
        JointTrajectoryPoint(positions=[0.1 * i, 0.2], velocities=[1.0, -1.0], accelerations=[0.0, 2.5],
                             time_from_start=Duration(sec=i, nanosec=500)),
        JointTrajectoryPoint(positions=[0.3], time_from_start=Duration(sec=i + 1)),
    ]
    diagnostics = DiagnosticArray(status=[
        DiagnosticStatus(level=DiagnosticStatus.WARN, name="controller", message=f"round {i}",
                         hardware_id="qarm", values=[KeyValue(key="rms", value=str(0.5 * i))]),
        DiagnosticStatus(level=DiagnosticStatus.OK, name="plant"),
    ])
    diagnostics.header.stamp.sec = i
    command = Float64MultiArray(data=[0.25 * i, -0.5, 1e-9])
    command.layout.dim = [MultiArrayDimension(label="joints", size=3, stride=3)]
    return [("reference", trajectory), ("diagnostics", diagnostics), ("joint_pwm_cmd", command)]


PUBLISHER_MAIN = r'''
def main():
    """Wait for a subscriber on every topic, publish, and exit once all is acknowledged.

    argv: joint_states COUNT | nested ROUNDS
    """
    import sys
    import time

    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    kind, count = sys.argv[1], int(sys.argv[2])
    if kind == "joint_states":
        messages = [("joint_states", joint_state(i)) for i in [*range(count), -1]]
    else:
        messages = [pair for i in range(count) for pair in nested_messages(i)]
    rclpy.init()
    node = rclpy.create_node("test_publisher")
    # Reliable and keeping every message until acknowledged: nothing is lost on the way.
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    publishers = {}
    for topic, message in messages:
        if topic not in publishers:
            publishers[topic] = node.create_publisher(type(message), topic, qos)
    deadline = time.monotonic() + 15.0
    while any(p.get_subscription_count() == 0 for p in publishers.values()):
        if time.monotonic() > deadline:
            sys.exit("test publisher: no subscriber")
        time.sleep(0.01)
    start = time.monotonic()
    for topic, message in messages:
        publishers[topic].publish(message)
    elapsed = time.monotonic() - start
    for publisher in publishers.values():
        if not publisher.wait_for_all_acked(Duration(seconds=15)):
            sys.exit("test publisher: not every message was acknowledged")
    print(f"published {len(messages)} messages in {elapsed:.3f} s", flush=True)
    node.destroy_node()
    rclpy.shutdown()


main()
'''


def write_publisher_script(folder: Path) -> Path:
    script = folder / "test_publisher.py"
    script.write_text("\n\n".join([inspect.getsource(joint_state), inspect.getsource(nested_messages),
                                   PUBLISHER_MAIN]))
    return script


# ---------------------------------------------------------------------------------------------
# Helpers


@pytest.fixture
def domain_id() -> int:
    return next(DOMAIN_IDS)


@contextmanager
def running(command: list[str], env: dict, cwd: Path):
    """Start `command`; whatever happens, it is not left running after the block."""
    process = subprocess.Popen([str(c) for c in command], env=env, cwd=cwd, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=PROCESS_TIMEOUT)


@contextmanager
def running_to(command: list, env: dict, log: Path):
    """Start `command` with its output into the file `log`; it is not left running (nor stopped)
    after the block."""
    with open(log, "w") as output:
        process = subprocess.Popen([str(c) for c in command], env=env, stdout=output, stderr=subprocess.STDOUT)
        try:
            yield process
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGCONT)
                process.kill()
            process.wait(timeout=PROCESS_TIMEOUT)


def recorder_command(*parameters: str) -> list[str]:
    assert RECORDER.exists(), f"{RECORDER} is missing: install the package (bash scripts/setup.sh test)"
    command = [RECORDER, "--ros-args"]
    for parameter in parameters:
        command += ["-p", parameter]
    return command


def as_plain(value):
    """A message (rclpy or mcap_ros2 decoded) as nested dicts/lists/numbers, for comparison."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: as_plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if hasattr(value, "__slots__") and hasattr(value, "_type"):  # mcap_ros2 decoded message
        return {name: as_plain(getattr(value, name)) for name in value.__slots__}
    if isinstance(value, bytes):  # rclpy `byte` fields; mcap_ros2 gives ints
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, (list, tuple, array.array)) or type(value).__name__ == "ndarray":
        return [as_plain(v) for v in value]
    return value


def read_bag(folder: Path):
    """(metadata.yaml as a dict, the MCAP file's path)."""
    metadata = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return metadata, folder / f"{folder.name}_0.mcap"


def decoded_messages(mcap_path: Path) -> list[tuple[str, object, object]]:
    """Every message of the file as (topic, mcap Message record, decoded message), file order."""
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
        return [(channel.topic, message, decoded)
                for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False)]


def mcap_summary(mcap_path: Path):
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream)
        return reader.get_header(), reader.get_summary(), list(reader.iter_metadata())


def record_types(mcap_path: Path) -> dict[str, int]:
    """How many records of each kind the file holds (summary section included)."""
    counts: dict[str, int] = {}
    with open(mcap_path, "rb") as stream:
        for record in StreamReader(stream, skip_magic=False, validate_crcs=True).records:
            counts[type(record).__name__] = counts.get(type(record).__name__, 0) + 1
    return counts


def serialized(message) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(message)


RELIABLE_VOLATILE = serialize_offered_qos_profiles([QosOffer(reliability="reliable", durability="volatile")])


# ---------------------------------------------------------------------------------------------
# Bag writer: format (no DDS)



def test_definition_text_is_byte_for_byte_what_rosbag2_writes(tmp_path):
    """Rebuild test_msgs/msg/Arrays from its .msg files and compare with the schema rosbag2's C++
    MCAP writer stored in the cdr_test fixture: same text, dependency order and separators."""
    fixture = FIXTURES / "cdr_test" / "cdr_test_0.mcap"
    if not fixture.exists():
        pytest.fail(f"rosbag2 fixture {fixture} is missing: the comparison with rosbag2 cannot run")
    _header, summary, _metadata = mcap_summary(fixture)
    schema = next(s for s in summary.schemas.values() if s.name == "test_msgs/msg/Arrays")
    rosbag2_text = schema.data.decode()
    # Split the stored text back into the .msg files it was made of.
    root_text, *dependencies = rosbag2_text.split(f"\n{DEFINITION_SEPARATOR}\n")
    share = tmp_path / "share"
    (share / "test_msgs" / "msg").mkdir(parents=True)
    (share / "test_msgs" / "msg" / "Arrays.msg").write_text(root_text)
    for part in dependencies:
        label, text = part.split("\n", 1)
        assert label.startswith("MSG: test_msgs/")
        (share / "test_msgs" / "msg" / f"{label.split('/')[-1]}.msg").write_text(text)

    definition = message_definition("test_msgs/msg/Arrays", [share])

    assert definition.encoding == schema.encoding == "ros2msg"
    assert definition.text == rosbag2_text


def test_nested_definitions_follow_rosbag2_conventions():
    definition = message_definition("trajectory_msgs/msg/JointTrajectory")
    assert definition.encoding == "ros2msg"
    labels = [line for line in definition.text.splitlines() if line.startswith("MSG: ")]
    # Depth first, sorted within a level, each type once, named pkg/Type as in the .msg files.
    assert labels == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
                      "MSG: trajectory_msgs/JointTrajectoryPoint", "MSG: builtin_interfaces/Duration"]
    assert definition.text.count(DEFINITION_SEPARATOR + "\n") == 4
    # The root text comes first, without a separator.
    assert definition.text.startswith("# The header is used to specify the coordinate frame")


def test_missing_definition_is_reported_not_raised(tmp_path):
    definition = message_definition("nonexistent_msgs/msg/Thing", [tmp_path])
    assert (definition.encoding, definition.text) == ("unknown", "")
    assert definition.missing == "nonexistent_msgs/msg/Thing"


def test_offered_qos_profiles_text_is_rosbag2_version_9():
    """Same layout as the fixtures (written by rosbag2), with the policies by name (version 9)."""
    offers = [QosOffer(reliability="reliable", durability="transient_local", depth=0,
                       lifespan_ns=10_000_000_000),
              QosOffer(reliability="best_effort", durability="volatile")]
    text = serialize_offered_qos_profiles(offers)

    assert text.startswith("- history: unknown\n  depth: 0\n  reliability: reliable\n  durability: transient_local\n"
                           "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
                           "  lifespan:\n    sec: 10\n    nsec: 0\n  liveliness: automatic\n")
    assert not text.endswith("\n")
    parsed = yaml.safe_load(text)
    assert [p["reliability"] for p in parsed] == ["reliable", "best_effort"]
    # Same keys in the same order as the profiles rosbag2 stored in the cdr_test fixture.
    fixture_profile = ("- history: 3\n  depth: 4\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 0\n"
                       "    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
                       "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false")
    assert list(parsed[0]) == list(yaml.safe_load(fixture_profile)[0])
    assert serialize_offered_qos_profiles([]) == "[]"
    with pytest.raises(ValueError, match="reliability"):
        QosOffer(reliability="sometimes", durability="volatile")


def test_the_loss_bound_record_keeps_the_name_older_bags_carry():
    # Part of the bag format: bags recorded by earlier versions name the record so, and a reader
    # looking for another name would no longer find their flush interval (a module move once
    # renamed it by accident, and every round-trip test still passed).
    assert LOSS_BOUND_METADATA == "rbf_controller.recorder"


def test_bag_writer_writes_a_rosbag2_mcap_bag(tmp_path):
    """Every part of the file that rosbag2 and MCAP tools rely on, and every value back."""
    topic_types = {
        "/joint_states": "sensor_msgs/msg/JointState",
        "/reference": "trajectory_msgs/msg/JointTrajectory",
        "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
        "/joint_pwm_cmd": "std_msgs/msg/Float64MultiArray",
        "/silent": "std_msgs/msg/Float64MultiArray",
    }
    folder = tmp_path / "bag"
    published = []
    with BagWriter(folder, chunk_size=4096) as bag:
        channels = {topic: bag.add_topic(topic, type_name, RELIABLE_VOLATILE)
                    for topic, type_name in topic_types.items()}
        for i in range(200):
            log_time = 1_000_000_000 + i * 2_000_000
            pairs = [("/joint_states", joint_state(i))]
            if i % 10 == 0:
                pairs += [("/" + topic, message) for topic, message in nested_messages(i)]
            for topic, message in pairs:
                bag.write(channels[topic], serialized(message), log_time, log_time - 1000)
                published.append((topic, message, log_time))

    metadata, mcap_path = read_bag(folder)
    assert mcap_path.name == "bag_0.mcap"
    header, summary, metadata_records = mcap_summary(mcap_path)

    # Header, schemas, channels as rosbag2's MCAP storage writes them.
    assert header.profile == "ros2"
    assert header.library.startswith("rbf_controller ")
    assert {s.name: s.encoding for s in summary.schemas.values()} == {
        "sensor_msgs/msg/JointState": "ros2msg", "trajectory_msgs/msg/JointTrajectory": "ros2msg",
        "diagnostic_msgs/msg/DiagnosticArray": "ros2msg", "std_msgs/msg/Float64MultiArray": "ros2msg",
    }  # one schema per type, shared by the two Float64MultiArray topics
    for channel in summary.channels.values():
        assert channel.message_encoding == "cdr"
        assert channel.metadata["offered_qos_profiles"] == RELIABLE_VOLATILE
    joint_states_channel = next(c for c in summary.channels.values() if c.topic == "/joint_states")
    assert joint_states_channel.metadata["topic_type_hash"] == JOINT_STATE_HASH

    # Indexes and summary: statistics, chunk indexes with message indexes, summary offsets.
    assert summary.statistics.message_count == len(published) == 260
    assert summary.statistics.channel_message_counts[channels["/joint_states"]] == 200
    assert channels["/silent"] not in summary.statistics.channel_message_counts
    assert summary.statistics.message_start_time == 1_000_000_000
    assert summary.statistics.message_end_time == 1_000_000_000 + 199 * 2_000_000
    assert len(summary.chunk_indexes) > 1  # 4 KiB chunks
    assert all(index.message_index_offsets for index in summary.chunk_indexes)
    records = record_types(mcap_path)
    assert records["ChunkIndex"] == len(summary.chunk_indexes)
    assert records["MessageIndex"] >= len(summary.chunk_indexes)
    assert records["SummaryOffset"] >= 4 and records["Statistics"] == 1 and records["Footer"] == 1

    # The loss bound of a killed recorder, written at open, and the rosbag2 metadata record that
    # the Jazzy MCAP reader looks for.
    assert [m.name for m in metadata_records] == [LOSS_BOUND_METADATA, "rosbag2"]
    assert metadata_records[0].metadata == {"flush_interval": "1.0", "chunk_size": "4096"}
    assert yaml.safe_load(metadata_records[1].metadata["serialized_metadata"]) == metadata

    # Every message decodes back to what was written, with its times.
    messages = decoded_messages(mcap_path)
    assert len(messages) == len(published)
    for (topic, record, decoded), (want_topic, want, log_time) in zip(messages, published):
        assert topic == want_topic
        assert (record.log_time, record.publish_time) == (log_time, log_time - 1000)
        assert as_plain(decoded) == as_plain(want)

    # metadata.yaml: rosbag2 version 9, counts per topic, the single file.
    assert metadata["version"] == 9
    assert metadata["storage_identifier"] == "mcap"
    assert metadata["ros_distro"] == "jazzy"
    assert metadata["message_count"] == 260
    assert (metadata["compression_format"], metadata["compression_mode"]) == ("", "")
    assert metadata["relative_file_paths"] == ["bag_0.mcap"]
    assert metadata["starting_time"]["nanoseconds_since_epoch"] == 1_000_000_000
    assert metadata["duration"]["nanoseconds"] == 199 * 2_000_000
    assert metadata["files"] == [{"path": "bag_0.mcap", "starting_time": metadata["starting_time"],
                                  "duration": metadata["duration"], "message_count": 260}]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in metadata["topics_with_message_count"]}
    assert counts == {"/joint_states": 200, "/reference": 20, "/diagnostics": 20, "/joint_pwm_cmd": 20,
                      "/silent": 0}
    topic = metadata["topics_with_message_count"][0]["topic_metadata"]
    assert topic == {"name": "/joint_states", "type": "sensor_msgs/msg/JointState", "serialization_format": "cdr",
                     "offered_qos_profiles": RELIABLE_VOLATILE, "type_description_hash": JOINT_STATE_HASH}


def test_metadata_yaml_has_the_fields_of_rosbag2_in_its_order(tmp_path):
    """Same keys as the metadata.yaml rosbag2 wrote in the cdr_test fixture (version 7), plus
    `ros_distro`, which version 8 added."""
    fixture = FIXTURES / "cdr_test" / "metadata.yaml"
    if not fixture.exists():
        pytest.fail(f"rosbag2 fixture {fixture} is missing: the comparison with rosbag2 cannot run")
    reference = yaml.safe_load(fixture.read_text())["rosbag2_bagfile_information"]
    with BagWriter(tmp_path / "bag") as bag:
        channel = bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", RELIABLE_VOLATILE)
        bag.write(channel, serialized(joint_state(0)), 5, 5)
    metadata, _ = read_bag(tmp_path / "bag")

    assert list(metadata) == list(reference) + ["ros_distro"]
    ours, theirs = metadata["topics_with_message_count"][0], reference["topics_with_message_count"][0]
    assert list(ours) == list(theirs)
    assert list(ours["topic_metadata"]) == list(theirs["topic_metadata"])
    assert list(metadata["files"][0]) == list(reference["files"][0])
    assert metadata["custom_data"] is None and reference["custom_data"] is None


def test_empty_bag_has_rosbag2_empty_times(tmp_path):
    with BagWriter(tmp_path / "empty") as bag:
        bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", "[]")
    metadata, mcap_path = read_bag(tmp_path / "empty")
    assert metadata["message_count"] == 0
    assert metadata["starting_time"]["nanoseconds_since_epoch"] == NO_MESSAGE_START_NS
    assert metadata["duration"]["nanoseconds"] == 0
    assert mcap_summary(mcap_path)[1].statistics.message_count == 0


def test_bag_writer_refuses_a_folder_that_is_not_empty(tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("keep me")
    with pytest.raises(BagWriterError, match="already exists and is not empty"):
        BagWriter(tmp_path / "taken")
    assert (tmp_path / "taken" / "notes.txt").read_text() == "keep me"
    with pytest.raises(BagWriterError, match="not one of none, zstd, lz4"):
        BagWriter(tmp_path / "other", compression="bzip2")


# ---------------------------------------------------------------------------------------------
# The recorder executable over DDS


@pytest.mark.parametrize("stop_signal, compression", [
    pytest.param(signal.SIGINT, "none", id="SIGINT"),
    pytest.param(signal.SIGTERM, "none", id="SIGTERM"),
    pytest.param(signal.SIGINT, "zstd", id="SIGINT-zstd"),
    pytest.param(signal.SIGINT, "lz4", id="SIGINT-lz4"),
])
def test_every_published_message_is_in_the_bag(tmp_path, domain_id, stop_signal, compression):
    """3000 JointStates and an end marker, as fast as the publisher can send them; the recorder
    finds the type from the graph; stopped right after the last message is acknowledged."""
    count = 3000
    env = ros_env(domain_id)
    publisher_script = write_publisher_script(tmp_path)
    command = recorder_command("topics:=[joint_states]", "output:=bag", f"compression:={compression}")
    with running(command, env, tmp_path) as recorder:
        publisher = subprocess.run([sys.executable, publisher_script, "joint_states", str(count)], env=env,
                                   cwd=tmp_path, capture_output=True, text=True, timeout=PROCESS_TIMEOUT)
        assert publisher.returncode == 0, publisher.stderr
        recorder.send_signal(stop_signal)
        _out, log = recorder.communicate(timeout=PROCESS_TIMEOUT)
        assert recorder.returncode == 0, log

    metadata, mcap_path = read_bag(tmp_path / "bag")
    assert metadata["message_count"] == count + 1
    [topic] = metadata["topics_with_message_count"]
    assert topic["topic_metadata"]["name"] == "/joint_states"
    assert topic["topic_metadata"]["type"] == "sensor_msgs/msg/JointState"
    assert topic["topic_metadata"]["type_description_hash"] == JOINT_STATE_HASH
    assert topic["message_count"] == count + 1
    offered = yaml.safe_load(topic["topic_metadata"]["offered_qos_profiles"])
    assert [(o["reliability"], o["durability"]) for o in offered] == [("reliable", "volatile")]
    assert f"recorded {count + 1} messages" in log

    header, summary, _ = mcap_summary(mcap_path)
    assert header.profile == "ros2"
    assert summary.statistics.message_count == count + 1
    [schema] = summary.schemas.values()
    assert (schema.name, schema.encoding) == ("sensor_msgs/msg/JointState", "ros2msg")
    [channel] = summary.channels.values()
    assert channel.metadata["offered_qos_profiles"] == topic["topic_metadata"]["offered_qos_profiles"]
    chunk_compression = "" if compression == "none" else compression
    assert {index.compression for index in summary.chunk_indexes} == {chunk_compression}

    messages = decoded_messages(mcap_path)
    assert [as_plain(decoded) for _, _, decoded in messages] == \
        [as_plain(joint_state(i)) for i in range(count)] + [as_plain(joint_state(-1))]
    log_times = [record.log_time for _, record, _ in messages]
    assert log_times == sorted(log_times)
    # The node runs on system time: log times are wall-clock times of receipt, after sending.
    assert all(0 < record.publish_time <= record.log_time for _, record, _ in messages)
    assert abs(log_times[-1] - time.time_ns()) < 60e9


def test_nested_types_are_recorded_by_their_given_types(tmp_path, domain_id):
    """Types given by parameter: subscribed before any publisher exists; the schemas of nested
    types decode with mcap_ros2, and every value comes back."""
    rounds = 5
    env = ros_env(domain_id)
    publisher_script = write_publisher_script(tmp_path)
    command = recorder_command(
        "topics:=[reference,diagnostics,joint_pwm_cmd]", "output:=nested",
        "types:=[trajectory_msgs/msg/JointTrajectory,diagnostic_msgs/msg/DiagnosticArray,"
        "std_msgs/msg/Float64MultiArray]",
    )
    with running(command, env, tmp_path) as recorder:
        publisher = subprocess.run([sys.executable, publisher_script, "nested", str(rounds)], env=env,
                                   cwd=tmp_path, capture_output=True, text=True, timeout=PROCESS_TIMEOUT)
        assert publisher.returncode == 0, publisher.stderr
        recorder.send_signal(signal.SIGINT)
        _out, log = recorder.communicate(timeout=PROCESS_TIMEOUT)
        assert recorder.returncode == 0, log

    metadata, mcap_path = read_bag(tmp_path / "nested")
    assert metadata["message_count"] == 3 * rounds
    _header, summary, _ = mcap_summary(mcap_path)
    schemas = {s.name: s.data.decode() for s in summary.schemas.values()}
    assert "MSG: trajectory_msgs/JointTrajectoryPoint" in schemas["trajectory_msgs/msg/JointTrajectory"]
    assert "MSG: diagnostic_msgs/KeyValue" in schemas["diagnostic_msgs/msg/DiagnosticArray"]
    assert "MSG: std_msgs/MultiArrayDimension" in schemas["std_msgs/msg/Float64MultiArray"]
    for channel in summary.channels.values():
        # Offers were read from the graph when the first message arrived.
        assert yaml.safe_load(channel.metadata["offered_qos_profiles"])[0]["reliability"] == "reliable"

    by_topic: dict[str, list] = {}
    for topic, _record, decoded in decoded_messages(mcap_path):
        by_topic.setdefault(topic, []).append(as_plain(decoded))
    expected: dict[str, list] = {}
    for i in range(rounds):
        for topic, message in nested_messages(i):
            expected.setdefault("/" + topic, []).append(as_plain(message))
    assert by_topic == expected


@pytest.mark.parametrize("parameters, reason", [
    ([], "parameter topics is required"),
    (["topics:=[joint_states]", "compression:=bzip2"], "compression 'bzip2' is not one of none, zstd, lz4"),
    (["topics:=joint_states"], "parameter topics must be a list of strings"),
    (["topics:=[a,b]", "types:=[std_msgs/msg/Float64]"], "types has 1 entries but topics has 2"),
    (["topics:=[a]", "types:=[no_such_msgs/msg/Thing]"], "no_such_msgs/msg/Thing is not installed"),
    (["topics:=[a]", "types:=[Float64]"], "is not a ROS interface type name"),
    (["topics:=[1abc]"], "'1abc' is not a valid topic name"),
    (["topics:=[joint_states]", "output:=taken"], "already exists and is not empty"),
    (["topics:=[joint_states]", "flush_interval:=0.0"], "flush_interval = 0.0 must be a positive, finite"),
])
def test_bad_parameters_are_refused_with_a_reason(tmp_path, domain_id, parameters, reason):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "other_bag_0.mcap").write_bytes(b"not ours")
    result = subprocess.run(recorder_command(*parameters), env=ros_env(domain_id), cwd=tmp_path,
                            capture_output=True, text=True, timeout=PROCESS_TIMEOUT)
    assert result.returncode == 2, result.stderr
    refusal = [line for line in result.stderr.splitlines() if "refusing to start" in line]
    assert len(refusal) == 1 and reason in refusal[0], result.stderr
    assert refusal[0].startswith("recorder: refusing to start: ")
    assert (tmp_path / "taken" / "other_bag_0.mcap").read_bytes() == b"not ours"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # no bag folder left behind


# ---------------------------------------------------------------------------------------------
# Recorder nodes inside the test process, over DDS


@contextmanager
def sender_and_recorder_context(domain: int):
    """(recorder context, `sender` node in a context of its own, owned): both contexts on
    `domain`; `owned(node)` returns the node and destroys it when the block ends, as the sender."""
    import rclpy

    with ros_context(domain) as recorder_context, ros_context(domain) as publisher_context, ExitStack() as nodes:
        sender = rclpy.create_node("sender", context=publisher_context)
        nodes.callback(sender.destroy_node)

        def owned(node):
            nodes.callback(node.destroy_node)
            return node

        yield recorder_context, sender, owned


def make_recorder(context, output: Path, topics: list[str], types: list[str] | None = None, **extra):
    from rclpy.parameter import Parameter

    from rbf_controller.nodes.recorder import Recorder

    overrides = [Parameter("topics", value=topics), Parameter("output", value=str(output))]
    if types:
        overrides.append(Parameter("types", value=types))
    overrides += [Parameter(name, value=value) for name, value in extra.items()]
    return Recorder(context=context, parameter_overrides=overrides)


def spin_until(executor, condition, timeout: float = 10.0, between=None) -> None:
    """Spin `executor` until `condition()` holds, calling `between()` before each spin."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout} s: {inspect.getsource(condition)}"
        if between is not None:
            between()
        executor.spin_once(timeout_sec=0.02)


def wait_for_subscriber(publisher, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while publisher.get_subscription_count() == 0:
        assert time.monotonic() < deadline, "no subscriber matched"
        time.sleep(0.01)


def test_stop_takes_every_message_still_queued(tmp_path, domain_id):
    """Messages delivered to the recorder but not yet taken when it is stopped (it is never spun
    here) are all written by shutdown()."""
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    count = 800
    with sender_and_recorder_context(domain_id) as (recorder_context, sender, owned):
        recorder = owned(make_recorder(recorder_context, tmp_path / "queued", ["joint_states"],
                                       ["sensor_msgs/msg/JointState"]))
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
        publisher = sender.create_publisher(JointState, "joint_states", qos)
        wait_for_subscriber(publisher)
        for i in range(count):
            publisher.publish(joint_state(i))
        # Acknowledged = in the recorder's subscription queue.
        assert publisher.wait_for_all_acked(Duration(seconds=10))
        recorder.shutdown()

    metadata, mcap_path = read_bag(tmp_path / "queued")
    assert metadata["message_count"] == count
    recorded = [as_plain(decoded) for _, _, decoded in decoded_messages(mcap_path)]
    assert recorded == [as_plain(joint_state(i)) for i in range(count)]


def test_parameters_cannot_change_while_recording(tmp_path, domain_id):
    from rclpy.parameter import Parameter

    with ros_context(domain_id) as context:
        # A real parameter also takes an integer.
        recorder = make_recorder(context, tmp_path / "fixed", ["joint_states"], ["sensor_msgs/msg/JointState"],
                                 flush_interval=2)
        try:
            assert recorder._bag.flush_interval == 2.0
            for name, value in [("compression", "zstd"), ("output", "elsewhere"), ("topics", ["other"]),
                                ("types", ["std_msgs/msg/Float64"]), ("flush_interval", 0.5)]:
                [result] = recorder.set_parameters([Parameter(name, value=value)])
                assert not result.successful and "read-only" in result.reason, (name, result.reason)
            assert recorder.get_parameter("compression").value == "none"
            assert recorder.get_parameter("output").value == str(tmp_path / "fixed")
            assert recorder.get_parameter("flush_interval").value == 2 and recorder._bag.flush_interval == 2.0
            described = recorder.describe_parameter("topics")
            assert described.read_only and "Topics to record" in described.description
            recorder.shutdown()
        finally:
            recorder.destroy_node()
    assert read_bag(tmp_path / "fixed")[0]["message_count"] == 0


def test_subscription_qos_adapts_to_the_publishers(tmp_path, domain_id):
    """Transient-local publishers' earlier messages are recorded (latched) and best-effort
    publishers are matched, whether the type is found from the graph or given by parameter
    (then subscribed at once, and again with the adapted QoS once the publisher appears)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    latched_qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort_qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
    topics = ["latched", "best_effort", "latched_given", "best_effort_given"]
    types = ["", "", "std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float64MultiArray"]
    expected_qos = {"/latched": (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL),
                    "/latched_given": (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL),
                    "/best_effort": (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE),
                    "/best_effort_given": (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)}
    with sender_and_recorder_context(domain_id) as (recorder_context, sender, owned):
        publishers = {topic: sender.create_publisher(Float64MultiArray, topic, latched_qos)
                      for topic in ("latched", "latched_given")}
        for i in range(5):  # before the recorder exists
            publishers["latched"].publish(Float64MultiArray(data=[float(i)]))
            publishers["latched_given"].publish(Float64MultiArray(data=[10.0 + i]))
        recorder = owned(make_recorder(recorder_context, tmp_path / "qos", topics, types))
        executor = SingleThreadedExecutor(context=recorder_context)
        executor.add_node(recorder)
        # The given types are subscribed at once, the best-effort one before its publisher exists.
        assert {"/latched_given", "/best_effort_given"} <= {s.topic_name for s in recorder.subscriptions}
        for topic in ("best_effort", "best_effort_given"):
            publishers[topic] = sender.create_publisher(Float64MultiArray, topic, best_effort_qos)

        def subscription_qos():
            return {s.topic_name: (s.qos_profile.reliability, s.qos_profile.durability)
                    for s in recorder.subscriptions}

        spin_until(executor, lambda: subscription_qos() == expected_qos)
        for topic in ("best_effort", "best_effort_given"):
            wait_for_subscriber(publishers[topic])
        for i in range(20):
            publishers["best_effort"].publish(Float64MultiArray(data=[100.0 + i]))
            publishers["best_effort_given"].publish(Float64MultiArray(data=[200.0 + i]))
            time.sleep(0.002)
        spin_until(executor, lambda: recorder.message_counts == {
            "/latched": 5, "/best_effort": 20, "/latched_given": 5, "/best_effort_given": 20})
        recorder.shutdown()

    metadata, mcap_path = read_bag(tmp_path / "qos")
    offered = {t["topic_metadata"]["name"]: yaml.safe_load(t["topic_metadata"]["offered_qos_profiles"])
               for t in metadata["topics_with_message_count"]}
    for topic in ("/latched", "/latched_given"):
        assert [(o["reliability"], o["durability"]) for o in offered[topic]] == [("reliable", "transient_local")]
    for topic in ("/best_effort", "/best_effort_given"):
        assert [(o["reliability"], o["durability"]) for o in offered[topic]] == [("best_effort", "volatile")]
    values = {}
    for topic, _record, decoded in decoded_messages(mcap_path):
        values.setdefault(topic, []).append(decoded.data[0])
    assert values == {"/latched": [0.0, 1.0, 2.0, 3.0, 4.0], "/latched_given": [10.0, 11.0, 12.0, 13.0, 14.0],
                      "/best_effort": [100.0 + i for i in range(20)],
                      "/best_effort_given": [200.0 + i for i in range(20)]}


def test_with_sim_time_the_bag_carries_sim_time(tmp_path, domain_id):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64MultiArray

    sim_start_ns = 1_000 * 10**9  # sim time 1000 s, far from the wall clock
    with sender_and_recorder_context(domain_id) as (recorder_context, sender, owned):
        clock = sender.create_publisher(Clock, "/clock", 10)
        commands = sender.create_publisher(Float64MultiArray, "joint_pwm_cmd", 10)
        recorder = owned(make_recorder(recorder_context, tmp_path / "sim", ["joint_pwm_cmd"],
                                       ["std_msgs/msg/Float64MultiArray"], use_sim_time=True))
        executor = SingleThreadedExecutor(context=recorder_context)
        executor.add_node(recorder)
        wait_for_subscriber(clock)
        wait_for_subscriber(commands)
        for i in range(3):
            now_ns = sim_start_ns + i * 2_000_000
            tick = Clock(clock=rclpy.time.Time(nanoseconds=now_ns).to_msg())
            # The clock subscription is best effort: sent again until the recorder has it.
            spin_until(executor, lambda: recorder.get_clock().now().nanoseconds == now_ns,
                       between=lambda: clock.publish(tick))
            commands.publish(Float64MultiArray(data=[float(i)]))
            spin_until(executor, lambda: recorder.message_counts.get("/joint_pwm_cmd") == i + 1)
        recorder.shutdown()

    metadata, mcap_path = read_bag(tmp_path / "sim")
    records = [record for _, record, _ in decoded_messages(mcap_path)]
    assert [r.log_time for r in records] == [sim_start_ns + i * 2_000_000 for i in range(3)]
    assert [r.publish_time for r in records] == [r.log_time for r in records]
    assert metadata["starting_time"]["nanoseconds_since_epoch"] == sim_start_ns
    assert metadata["duration"]["nanoseconds"] == 4_000_000


# ---------------------------------------------------------------------------------------------
# Faults: a disk that fills, a recorder that is killed


def records_of(mcap_path: Path) -> list:
    """Every record of an MCAP file in order, read linearly (a killed file has no footer: the
    records up to where it ends)."""
    records = []
    with open(mcap_path, "rb") as stream:
        try:
            for record in StreamReader(stream, skip_magic=False, validate_crcs=True).records:
                records.append(record)
        except EndOfFile:  # where an unfinished file stops (a CRC error is not caught here)
            pass
    return records


def check_finished_as_far_as_it_got(folder: Path, kept: int) -> None:
    """The bag of a failed recording: its file opens, CRCs hold, its summary (if any) and
    metadata.yaml (if any) count the `kept` messages it holds."""
    mcap_path = folder / f"{folder.name}_0.mcap"
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        in_file = sum(1 for _ in reader.iter_messages(log_time_order=False))
    assert in_file == kept
    if summary is not None:
        assert summary.statistics.message_count == kept
        assert sum(index.message_end_time >= index.message_start_time for index in summary.chunk_indexes) == \
            len(summary.chunk_indexes) == summary.statistics.chunk_count
    if (folder / "metadata.yaml").exists():
        metadata, _ = read_bag(folder)
        assert metadata["message_count"] == kept
        assert sum(t["message_count"] for t in metadata["topics_with_message_count"]) == kept


def test_check_flush_interval_takes_positive_finite_seconds():
    assert check_flush_interval(2) == 2.0 and isinstance(check_flush_interval(2), float)
    for bad in (0, 0.0, -1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="flush_interval"):
            check_flush_interval(bad)


def test_a_chunk_is_written_once_its_first_message_is_flush_interval_old(tmp_path):
    """On a steady clock the test sets: nothing reaches the file while the chunk is young, all of
    it once its first message is flush_interval old (at a write, or at flush_if_due), and the
    unfinished file is readable up to there by a linear pass."""
    now = [100.0]
    bag = BagWriter(tmp_path / "aged", flush_interval=1.0, clock=lambda: now[0])
    try:
        channel = bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", RELIABLE_VOLATILE)
        size_at_open = bag.mcap_path.stat().st_size
        for i, t in enumerate((100.0, 100.3, 100.6)):
            now[0] = t
            bag.write(channel, serialized(joint_state(i)), i, i)
        now[0] = 100.8
        assert not bag.flush_if_due() and bag.messages_in_file == 0
        assert bag.mcap_path.stat().st_size == size_at_open
        assert bag.flush_if_due(ahead=0.25)  # due before the caller's next look
        assert bag.messages_in_file == 3 and bag.mcap_path.stat().st_size > size_at_open
        now[0] = 102.0
        bag.write(channel, serialized(joint_state(3)), 3, 3)  # starts a new chunk
        now[0] = 103.0
        bag.write(channel, serialized(joint_state(4)), 4, 4)  # that chunk is 1 s old: written now
        assert bag.messages_in_file == 5
        records = records_of(bag.mcap_path)
        kinds = [type(r).__name__ for r in records]
        assert kinds.count("MessageIndex") == 2 and "Footer" not in kinds  # one per chunk of one channel
        [loss_bound] = [r for r in records if type(r).__name__ == "Metadata"]
        assert (loss_bound.name, loss_bound.metadata) == (LOSS_BOUND_METADATA,
                                                          {"flush_interval": "1.0", "chunk_size": str(1024 * 1024)})
        assert kinds.index("Metadata") < kinds.index("Message")  # a killed file has it too
        messages = [r for r in records if type(r).__name__ == "Message"]
        assert [m.log_time for m in messages] == [0, 1, 2, 3, 4]
    finally:
        bag.close()
    assert read_bag(tmp_path / "aged")[0]["message_count"] == 5


@pytest.mark.parametrize("disk_size, reserve, endings", [
    pytest.param("2m", 1024 * 1024, {"summary"}, id="reserve"),
    # No disk held back: what the last page of the file has room for, nothing more.
    pytest.param("64k", 0, {"summary", "bare", "none"}, id="no-reserve"),
])
def test_a_full_disk_fails_the_write_and_the_bag_keeps_what_its_file_holds(tmp_path, disk_size, reserve, endings):
    with small_disk(tmp_path / "disk", disk_size) as disk:
        bag = BagWriter(disk / "full", chunk_size=16 * 1024, reserve=reserve)
        channel = bag.add_topic("/joint_pwm_cmd", "std_msgs/msg/Float64MultiArray", RELIABLE_VOLATILE)
        from std_msgs.msg import Float64MultiArray

        payload = serialized(Float64MultiArray(data=[float(i) for i in range(250)]))
        written = 0
        with pytest.raises(BagWriteFailed, match=r"cannot write .*full_0\.mcap: \[Errno 28\] No space left") as failed:
            for written in range(100_000):
                bag.write(channel, payload, written, written)
        assert failed.value.os_error.errno == 28
        kept = bag.messages_in_file
        assert 0 < kept <= written
        with pytest.raises(BagWriterError, match="takes no more messages"):
            bag.write(channel, payload, 0, 0)
        with pytest.raises(BagWriteFailed) as closing:
            bag.close()
        assert closing.value.kept == kept and closing.value.ending in endings
        assert str(closing.value).startswith(str(failed.value))
        if reserve:
            assert closing.value.metadata_written  # the reserve made room for both
        assert (disk / "full" / "metadata.yaml").exists() == closing.value.metadata_written
        assert sorted(p.name for p in (disk / "full").iterdir()) == \
            ["full_0.mcap"] + (["metadata.yaml"] if closing.value.metadata_written else [])
        if closing.value.ending != "none":
            check_finished_as_far_as_it_got(disk / "full", kept)


def test_a_full_disk_stops_the_recorder_with_a_reason_and_a_nonzero_exit(tmp_path, domain_id):
    """The recorder executable on a 3 MiB disk, sent 16 KiB messages until the disk fills: one
    error line naming the file and ENOSPC, no traceback, exit code 3, and a bag that opens."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from rbf_controller.nodes.recorder import WRITE_FAILED_EXIT_CODE

    with small_disk(tmp_path / "disk", "3m") as disk, ros_context(domain_id) as context:
        import rclpy

        sender = rclpy.create_node("sender", context=context)
        try:
            publisher = sender.create_publisher(
                Float64MultiArray, "joint_pwm_cmd",
                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE))
            command = recorder_command("topics:=[joint_pwm_cmd]", "types:=[std_msgs/msg/Float64MultiArray]",
                                       f"output:={disk / 'bag'}")
            with running(command, ros_env(domain_id), tmp_path) as recorder:
                wait_for_subscriber(publisher)
                message = Float64MultiArray(data=[float(i) for i in range(2000)])
                sent, deadline = 0, time.monotonic() + PROCESS_TIMEOUT
                while recorder.poll() is None:
                    assert time.monotonic() < deadline, f"the recorder still runs after {sent} messages"
                    message.data[0] = float(sent)
                    publisher.publish(message)
                    sent += 1
                    time.sleep(0.001)
                _out, log = recorder.communicate(timeout=PROCESS_TIMEOUT)
        finally:
            sender.destroy_node()
        assert recorder.returncode == WRITE_FAILED_EXIT_CODE, log
        assert "Traceback" not in log, log
        reasons = [line for line in log.splitlines() if "No space left on device" in line]
        assert len(reasons) == 1, log  # one line says why, once
        mcap_path = disk / "bag" / "bag_0.mcap"
        assert f"cannot write {mcap_path}: [Errno 28] No space left on device; stopped after " in reasons[0]
        [finished] = [line for line in log.splitlines() if "is incomplete" in line]
        kept = int(finished.split(": ", 2)[-1].split(" messages kept")[0].rsplit(" ", 1)[-1])
        assert kept > 0 and "metadata.yaml written" in finished, log  # the reserve made room
        check_finished_as_far_as_it_got(disk / "bag", kept)


def test_a_killed_recorder_loses_at_most_flush_interval(tmp_path, domain_id):
    """Controller states at 200 Hz (a chunk would take minutes to fill), the recorder killed with
    SIGKILL mid-stream: bag_reader reads the unfinished bag, every message up to the newest is
    there, and the newest was sent within flush_interval (plus scheduling margin) of the kill."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from rbf_controller.bags.reader import read_controller_state
    from rbf_controller.nodes.controller import state_message
    from rbf_controller.core.state_layout import STATE_FIELDS

    flush_interval, margin, rate = 0.5, 0.3, 200.0
    with ros_context(domain_id) as context:
        import rclpy

        sender = rclpy.create_node("sender", context=context)
        try:
            publisher = sender.create_publisher(
                type(state_message(["shoulder_joint"], 1)), "controller_state",
                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE))
            command = recorder_command("topics:=[controller_state]", "types:=[std_msgs/msg/Float64MultiArray]",
                                       "output:=killed", f"flush_interval:={flush_interval}")
            with running(command, ros_env(domain_id), tmp_path) as recorder:
                wait_for_subscriber(publisher)
                message = state_message(["shoulder_joint"], 1)
                stamp, position = STATE_FIELDS.index("stamp"), STATE_FIELDS.index("position")
                start = time.monotonic()
                for i in itertools.count():
                    due = start + i / rate
                    if due > start + 2.3:  # 2.3 s: a few flushes, the kill between two of them
                        break
                    time.sleep(max(0.0, due - time.monotonic()))
                    message.data[stamp] = time.monotonic()
                    message.data[position] = float(i)
                    publisher.publish(message)
                killed_at = time.monotonic()
                recorder.send_signal(signal.SIGKILL)
                recorder.wait(PROCESS_TIMEOUT)
        finally:
            sender.destroy_node()
    assert recorder.returncode == -signal.SIGKILL
    bag = tmp_path / "killed"
    assert not (bag / "metadata.yaml").exists()
    series = read_controller_state(bag)
    assert series.origin.truncated_files == (bag / "killed_0.mcap",)
    indices = series["position"]
    assert list(indices) == list(range(len(indices)))  # nothing missing up to the newest
    loss = killed_at - series["stamp"][-1]
    assert loss <= flush_interval + margin, f"the newest message kept was sent {loss:.3f} s before the kill"
    assert len(indices) >= rate * (2.3 - flush_interval - margin)


# ---------------------------------------------------------------------------------------------
# A stalled recorder process (SIGSTOP), with the loop it records


def test_the_recorder_brings_its_transport_profile_unless_the_user_set_one():
    """The executable's Fast DDS profile is config/fastdds_recorder.xml, with the port size the
    node reports; a profile the user named in either variable is left as it is."""
    import xml.etree.ElementTree as ElementTree

    from rbf_controller.nodes.recorder import SHM_PORT_QUEUE_CAPACITY, transport_profile_note, use_transport_profile
    from rbf_controller.paths import config_file

    environ = {"ROS_DOMAIN_ID": "40"}
    use_transport_profile(environ)
    profile = config_file("fastdds_recorder.xml")
    assert environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == environ["FASTDDS_DEFAULT_PROFILES_FILE"] == str(profile)
    assert f"{SHM_PORT_QUEUE_CAPACITY}-message shared-memory port" in transport_profile_note(environ)
    namespace = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    capacities = [int(e.text) for e in ElementTree.parse(profile).getroot().iterfind(".//f:port_queue_capacity", namespace)]
    assert capacities == [SHM_PORT_QUEUE_CAPACITY]
    for variable in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        users = {variable: "/etc/my_fastdds.xml"}
        use_transport_profile(users)
        assert users == {variable: "/etc/my_fastdds.xml"}
        assert "/etc/my_fastdds.xml from the environment" in transport_profile_note(users)


STALLED_TOPICS = ("joint_states", "joint_pwm_cmd", "controller_state")
STALL_RATE_HZ = 100.0  # the loop's rate here: the stalls below are in steps, whatever the machine's load
STALL_SECONDS = 2.0  # 200 steps: within the 250 doc/nodes.md promises for joint_pwm_cmd


def test_a_recorder_stopped_for_200_steps_still_records_every_message(tmp_path, domain_id):
    """The recorder's process is stopped (SIGSTOP) twice for 2 s while plant, controller and
    reference run at 100 Hz: 200 steps each time, within the ~250 steps doc/nodes.md says the
    recorder survives (the controller's shared-memory buffers hold them; its own port, 8192
    messages, and port health timeout, 10 s, from config/fastdds_recorder.xml). With Fast DDS's
    defaults its 512-message port overflows after ~170 steps of these three topics and the
    writers drop it as unhealthy after 1-2 s; joint_pwm_cmd's writer keeps 10, so commands were lost.

    The bag must hold every message a never-stopped subscriber in this process received (the
    writers' sequence numbers show it missed none): every command, every controller_state row
    (by stamp), every JointState; and the recorder must report no loss."""
    import threading
    from collections import Counter

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from rbf_controller.bags.reader import read_controller_state

    env = {**ros_env(domain_id), "PYTHONUNBUFFERED": "1"}
    for variable in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        env.pop(variable, None)  # the recorder's own profile, as a user starting it gets
    bag = tmp_path / "bag"
    received = {topic: [] for topic in STALLED_TOPICS}  # (source time [ns], sequence number, bytes)
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("stall_witness", context=context)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    witnesses = [node.create_subscription(JointState if topic == "joint_states" else Float64MultiArray, topic,
                                          lambda data, info, into=received[topic]: into.append(
                                              (info["source_timestamp"], info["publication_sequence_number"],
                                               data)),
                                          qos, raw=True)
                 for topic in STALLED_TOPICS]
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stop_spinning = threading.Event()
    spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05)
                                               for _ in iter(stop_spinning.is_set, True)], daemon=True)
    spinner.start()
    logs = {}

    def start(name, *parameters):
        logs[name] = tmp_path / f"{name}.log"
        command = [Path(sys.executable).parent / name, "--ros-args", *(a for p in parameters for a in ("-p", p))]
        return stack.enter_context(running_to(command, env, logs[name]))

    def wait_for(condition, what):
        deadline = time.monotonic() + PROCESS_TIMEOUT
        while not condition():
            assert time.monotonic() < deadline, f"{what}:\n" + "\n".join(
                f"--- {name}\n{path.read_text()[-1500:]}" for name, path in logs.items())
            time.sleep(0.05)

    stalls = []  # (stopped, continued) [ns, system clock, as the source timestamps]
    try:
        with ExitStack() as stack:
            recorder = start("recorder", f"topics:=[{','.join(STALLED_TOPICS)}]", f"output:={bag}")
            processes = {"recorder": recorder,
                         "plant": start("plant", f"sample_period:={1 / STALL_RATE_HZ}"),
                         "controller": start("controller", "kernel:=gaussian")}
            wait_for(lambda: all(f"matched on /{t}" in logs["recorder"].read_text() for t in STALLED_TOPICS),
                     "the recorder did not match every topic")
            # The witness too, before the reference starts the commands: it must hold every one
            # from the first (seen once on a loaded machine: it matched 183 commands late).
            wait_for(lambda: all(w.get_publisher_count() > 0 for w in witnesses), "the witness did not match every topic")
            time.sleep(0.3)  # the writers' side of the match (ros_helpers.wait_matched's settle)
            processes["reference"] = start("reference", "shape:=sine", "duration:=60.0")
            wait_for(lambda: len(received["joint_pwm_cmd"]) > STALL_RATE_HZ / 2, "no commands")
            for _ in range(2):
                stopped = time.time_ns()
                recorder.send_signal(signal.SIGSTOP)
                time.sleep(STALL_SECONDS)
                recorder.send_signal(signal.SIGCONT)
                stalls.append((stopped, time.time_ns()))
                # Time to take the backlog before the next stall: on a loaded machine 1 s was not
                # always enough, and two stalls' backlogs together exceed what the writers keep.
                time.sleep(3.0)
            for name in ("controller", "reference", "plant", "recorder"):  # the recorder last: it gets all
                processes[name].send_signal(signal.SIGINT)
                assert processes[name].wait(timeout=PROCESS_TIMEOUT) == 0, logs[name].read_text()[-2000:]
    finally:
        stop_spinning.set()
        spinner.join(timeout=5.0)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)

    recorder_log = logs["recorder"].read_text()
    assert "lost in transport" not in recorder_log, recorder_log[-2000:]
    with open(bag / "bag_0.mcap", "rb") as stream:
        in_bag = {topic: Counter() for topic in STALLED_TOPICS}
        for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            in_bag[channel.topic.lstrip("/")][message.data] += 1
    for topic in STALLED_TOPICS:
        sequences = [sequence for _, sequence, _ in received[topic]]
        assert sequences == list(range(sequences[0], sequences[0] + len(sequences))), f"the witness missed {topic}"
        during = [t for t, _, _ in received[topic] if any(a <= t < b for a, b in stalls)]
        assert len(during) >= 2 * 0.9 * STALL_RATE_HZ * STALL_SECONDS, f"{topic}: too few sent while stopped"
        missing = Counter(data for _, _, data in received[topic]) - in_bag[topic]
        # JointStates published before the recorder matched are the only ones it may lack.
        first_recorded = next(i for i, (_, _, data) in enumerate(received[topic]) if in_bag[topic][data])
        assert sum(missing.values()) <= (first_recorded if topic == "joint_states" else 0), \
            f"{topic}: {sum(missing.values())} of {len(received[topic])} missing from the bag"
    assert received["joint_pwm_cmd"][0][1] == 1  # the witness has every command from the first
    rows = read_controller_state(bag)
    summary = next(line for line in logs["controller"].read_text().splitlines() if "summary:" in line)
    steps = int(summary.split("steps ")[1].split(",")[0])
    assert len(rows) == steps and len(set(rows["stamp"])) == steps  # every step's row, once
