"""`metrics` on raw robot bags: JointState + JointTrajectory reference + Float64MultiArray PWM.

The bags are written as `ros2 bag record -s mcap /qarm/joint_states /reference /qarm/joint_pwm_cmd`
writes them (profile ros2, ros2msg schemas with their dependencies, cdr payloads, QoS and type-hash
channel metadata; optionally metadata.yaml and per-message compression), with the mcap writer and
mcap_ros2's CDR encoder. The trials in them come from the package's own pure core: the offline
study's controller against the simulated joint, and a plain PD controller as "the vendor's".
"""

from __future__ import annotations

import dataclasses
import math
import struct
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard
from conftest import CONFIG, FIXTURES
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

import test_bag_reader as state_bags
from helpers import read_csv, run_metrics
from rbf_controller.bags.reader import (
    JOINT_STATE_TYPE,
    JOINT_TRAJECTORY_TYPE,
    BagError,
    MissingTopic,
    decode_joint_trajectory,
    read_controller_state,
    read_raw_trial,
    topics,
)
from rbf_controller.bags.rosbag2_format import TopicRecord, bag_metadata, message_definition, metadata_yaml
from rbf_controller.bags.writer import BagWriter
from rbf_controller.core import metrics
from rbf_controller.core.inputs import SampledTrajectory
from rbf_controller.core.state_layout import STATE_FIELDS
from rbf_controller.core.trajectories import sample
from rbf_controller.report.tables import STEP_COLUMNS
from rbf_controller.scoring.metrics_cli import bag_metrics
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
from sim_plant.joint import SimulatedJoint

MULTIARRAY_TYPE = "std_msgs/msg/Float64MultiArray"
QARM_JOINTS = ("base_joint", "shoulder_joint", "elbow_joint", "wrist_joint", "gripper_joint")
JOINT = "shoulder_joint"
STATE_TOPIC, REFERENCE_TOPIC, PWM_TOPIC = "/qarm/joint_states", "/reference", "/qarm/joint_pwm_cmd"
RAW_OPTIONS = ["--state-topic", STATE_TOPIC, "--reference-topic", REFERENCE_TOPIC, "--pwm-topic", PWM_TOPIC]
DT_NS = 2_000_000  # 500 Hz
# When the recorder logs what the driver and the controller sent: the state 0.1 ms after its
# stamp, the command computed from it 0.3 ms after that stamp (transport and the control step).
STATE_LATENCY_NS, COMMAND_LATENCY_NS = 100_000, 300_000
QOS = "- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: volatile\n"
CODECS = {"zstd": zstandard.ZstdCompressor().compress, "lz4": lz4.frame.compress}


def _definition(type_name: str):
    return message_definition(type_name)


ENCODERS = {name: serialize_dynamic(name, _definition(name).text)[name]
            for name in (JOINT_STATE_TYPE, JOINT_TRAJECTORY_TYPE, MULTIARRAY_TYPE)}


# --------------------------------------------------------------------------------------------
# Trials


@dataclasses.dataclass
class Trial:
    """One run of a joint: what the driver measured, what was commanded, what was tracked.

    stamps_ns (N,) int64 [ns]; position, velocity (N,) [rad, rad/s]; pwm (N,) [-], pwm[k]
    computed from sample k; reference (N,) [rad] at each sample, as the controller used it;
    reference_points: (times_ns (M,), positions, velocities, accelerations (M,)) of the
    JointTrajectory that was sent (time_from_start from the first sample).
    """

    stamps_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    pwm: np.ndarray
    reference: np.ndarray
    reference_velocity: np.ndarray
    reference_points: tuple
    record: object = None  # the study's Trace, for ours

    def shifted(self, offset_ns: int) -> "Trial":
        return dataclasses.replace(self, stamps_ns=self.stamps_ns + offset_ns)


def _study(reference: str, duration: float) -> StudyConfig:
    return StudyConfig.from_file(CONFIG / "study.yaml").subset(kernels=["gaussian"], references=[reference],
                                                                duration=duration)


def ours_trial(reference: str = "square", duration: float = 12.0) -> Trial:
    """The study's gaussian-kernel controller on `reference`, simulated offline."""
    study = _study(reference, duration)
    (record,) = simulate(study.trials(), study.plant, study.samples)
    stamps_ns = np.arange(study.samples, dtype=np.int64) * DT_NS
    q_ref, qd_ref, qdd_ref = sample(study.trials()[0].reference, record.time)
    return Trial(stamps_ns, record.position, record.velocity, record.pwm, record.reference, qd_ref,
                 (stamps_ns, q_ref, qd_ref, qdd_ref), record)


def vendor_trial(reference: str = "square", duration: float = 12.0, kp: float = 150.0, kd: float = 8.0) -> Trial:
    """A plain PD controller (the vendor's, say) on the same joint and reference: PWM =
    clip((kp (q_d − q) + kd (q_d' − q')) / torque_per_pwm, ±1), no model, no estimator."""
    study = _study(reference, duration)
    plant = SimulatedJoint(study.plant, lanes=1)
    samples = study.samples
    stamps_ns = np.arange(samples, dtype=np.int64) * DT_NS
    q_ref, qd_ref, qdd_ref = sample(study.trials()[0].reference, stamps_ns * 1e-9)
    state = plant.initial_state()
    position, velocity, pwm = np.empty(samples), np.empty(samples), np.empty(samples)
    for k in range(samples):
        measured = plant.measure(state)
        position[k], velocity[k] = measured.position[0], measured.velocity[0]
        torque = kp * (q_ref[k] - position[k]) + kd * (qd_ref[k] - velocity[k])
        pwm[k] = min(max(torque / study.plant.torque_per_pwm, -1.0), 1.0)
        state = plant.step(state, pwm[k:k + 1])
    return Trial(stamps_ns, position, velocity, pwm, q_ref, qd_ref, (stamps_ns, q_ref, qd_ref, qdd_ref))


# --------------------------------------------------------------------------------------------
# Messages and bags


def joint_state_message(stamp_ns: int, joints, positions, velocities) -> dict:
    return {"header": {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000},
                       "frame_id": ""},
            "name": list(joints), "position": list(positions), "velocity": list(velocities),
            "effort": [0.0] * len(joints)}


def trajectory_message(joints, times_ns, positions, velocities=(), accelerations=(), stamp_ns: int = 0) -> dict:
    """positions etc.: one sequence per point (or a 1-D array for one joint)."""
    def per_point(values, k):
        if len(values) == 0:
            return []
        value = values[k]
        return list(np.atleast_1d(np.asarray(value, dtype=float)))

    return {"header": {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000},
                       "frame_id": ""},
            "joint_names": list(joints),
            "points": [{"positions": per_point(positions, k), "velocities": per_point(velocities, k),
                        "accelerations": per_point(accelerations, k), "effort": [],
                        "time_from_start": {"sec": int(t) // 1_000_000_000, "nanosec": int(t) % 1_000_000_000}}
                       for k, t in enumerate(times_ns)]}


def command_message(values, label: str | None) -> dict:
    dims = [] if label is None else [{"label": label, "size": len(values), "stride": len(values)}]
    return {"layout": {"dim": dims, "data_offset": 0}, "data": [float(v) for v in values]}


@dataclasses.dataclass
class BagMessage:
    topic: str
    log_time_ns: int
    message: dict


def trial_messages(trial: Trial, *, joints=QARM_JOINTS, joint=JOINT, pwm_label: str | None = JOINT,
                   with_pwm=True, reference_stamp_ns: int = 0) -> list[BagMessage]:
    """The three topics of a trial as a robot would record them: the reference once, before the
    first state; a JointState of every joint per sample (the others held still); the command
    computed from each sample, logged after it."""
    others = {name: 0.1 * (k + 1) for k, name in enumerate(joints)}
    index = joints.index(joint)
    first = int(trial.stamps_ns[0])
    messages = [BagMessage(REFERENCE_TOPIC, first, trajectory_message(
        [joint], *trial.reference_points, stamp_ns=reference_stamp_ns))]
    for k, stamp in enumerate(trial.stamps_ns.tolist()):
        positions = [others[name] for name in joints]
        velocities = [0.0] * len(joints)
        positions[index], velocities[index] = trial.position[k], trial.velocity[k]
        messages.append(BagMessage(STATE_TOPIC, stamp + STATE_LATENCY_NS,
                                   joint_state_message(stamp, joints, positions, velocities)))
        if with_pwm:
            messages.append(BagMessage(PWM_TOPIC, stamp + COMMAND_LATENCY_NS,
                                       command_message([trial.pwm[k]], pwm_label)))
    return messages


TOPIC_TYPES = {STATE_TOPIC: JOINT_STATE_TYPE, REFERENCE_TOPIC: JOINT_TRAJECTORY_TYPE, PWM_TOPIC: MULTIARRAY_TYPE}


def write_raw_bag(folder: Path, messages: list[BagMessage], *, message_compression: str | None = None,
                  metadata: bool = True, chunk_compression: str = "zstd", topic_types=None) -> Path:
    """Write `messages` as a rosbag2 bag folder `<folder>/<name>_0.mcap`, as rosbag2 does.

    message_compression  "zstd" or "lz4": every payload is compressed as one frame
                         (`ros2 bag record --compression-mode message`), and metadata.yaml says so
    metadata             write metadata.yaml (a killed recorder leaves none)
    """
    topic_types = topic_types or TOPIC_TYPES
    folder.mkdir(parents=True)
    file = folder / f"{folder.name}_0.mcap"
    counts = {topic: 0 for topic in topic_types}
    with open(file, "wb") as stream:
        writer = McapWriter(stream, chunk_size=256 * 1024,
                            compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                         "none": CompressionType.NONE}[chunk_compression])
        writer.start(profile="ros2", library="rosbag2 (test_raw_bags)")
        channels = {}
        for topic, type_name in topic_types.items():
            definition = _definition(type_name)
            schema_id = writer.register_schema(type_name, definition.encoding, definition.text.encode())
            channels[topic] = writer.register_channel(topic, "cdr", schema_id,
                                                      metadata={"offered_qos_profiles": QOS, "topic_type_hash": ""})
        for sequence, item in enumerate(messages):
            payload = ENCODERS[topic_types[item.topic]](item.message)
            if message_compression:
                payload = CODECS[message_compression](payload)
            log_time = int(item.log_time_ns)
            writer.add_message(channels[item.topic], log_time, payload, log_time, sequence)
            counts[item.topic] += 1
        writer.finish()
    if metadata:
        log_times = [int(item.log_time_ns) for item in messages]
        records = [TopicRecord(topic, type_name, QOS, "", k + 1, counts[topic])
                   for k, (topic, type_name) in enumerate(topic_types.items())]
        info = bag_metadata(relative_file_path=file.name, topics=records, starting_time_ns=min(log_times),
                            duration_ns=max(log_times) - min(log_times))
        if message_compression:
            info.update(compression_format=message_compression, compression_mode="MESSAGE")
        (folder / "metadata.yaml").write_text(metadata_yaml(info))
    return folder


def write_controller_state_bag(where: Path, name: str, trial: Trial, **options) -> Path:
    """The same trial as our controller records it: /controller_state, stamp = control time
    [ns] · 1e-9, as the controller writes it."""
    record = trial.record
    signals = {
        "stamp": trial.stamps_ns * 1e-9, "reference": trial.reference, "reference_velocity": trial.reference_velocity,
        "position": trial.position, "velocity": trial.velocity, "error": trial.position - trial.reference,
        "error_rate": trial.velocity - trial.reference_velocity,
        "combined_error": record.combined_error if record is not None else np.zeros_like(trial.position),
        "disturbance_estimate": record.disturbance_estimate if record is not None else np.zeros_like(trial.position),
        "weight_norm": record.weight_norm if record is not None else np.zeros_like(trial.position),
        "torque": record.torque if record is not None else np.zeros_like(trial.position), "pwm": trial.pwm,
    }
    return state_bags.write_bag(where, name, state_bags.as_rows([signals]), **options)




def _raw(bag, **options):
    return read_raw_trial(bag, state_topic=STATE_TOPIC, reference_topic=REFERENCE_TOPIC,
                          pwm_topic=options.pop("pwm_topic", PWM_TOPIC), joint=options.pop("joint", JOINT), **options)


def _one_line_exit_2(code: int, stderr: str, *needles: str) -> str:
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("metrics: "), stderr
    assert "Traceback" not in stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------------------------
# The JointTrajectory decoder against mcap_ros2's


def encode_joint_trajectory(stamp_ns, joints, points, *, little_endian=True) -> bytes:
    """Plain CDR of a JointTrajectory, written independently of the decoder under test.

    points: [(time_ns, positions, velocities, accelerations, effort)]. Alignment counts from
    the end of the 4-byte header.
    """
    order = "<" if little_endian else ">"
    out = bytearray(b"\x00\x01\x00\x00" if little_endian else b"\x00\x00\x00\x00")

    def align(size):
        while (len(out) - 4) % size:
            out.append(0)

    def u32(value, code="I"):
        align(4)
        out.extend(struct.pack(order + code, value))

    def string(text):
        raw = text.encode() + b"\0"
        u32(len(raw))
        out.extend(raw)

    u32(stamp_ns // 1_000_000_000, "i")
    u32(stamp_ns % 1_000_000_000)
    string("")
    u32(len(joints))
    for name in joints:
        string(name)
    u32(len(points))
    for time_ns, *sequences in points:
        for values in sequences:
            u32(len(values))
            if len(values):
                align(8)
                out.extend(struct.pack(f"{order}{len(values)}d", *values))
        u32(time_ns // 1_000_000_000, "i")
        u32(time_ns % 1_000_000_000)
    return bytes(out)


def _points_dict(points):
    return [{"positions": list(p), "velocities": list(v), "accelerations": list(a), "effort": list(e),
             "time_from_start": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}}
            for t, p, v, a, e in points]


def _as_rows(values) -> list[list[float]]:
    return [list(np.atleast_1d(row)) for row in values]


TRAJECTORY_CASES = {
    "setpoint": [(0, [0.3], [], [], [])],
    "uniform, one joint": [(k * DT_NS, [0.1 * k], [0.2], [-0.5 * k], []) for k in range(7)],
    "uniform, two joints, effort": [(k * 3_000_000_000, [k, -k], [1.5, 2.5], [0.0, 0.1], [9.0]) for k in range(5)],
    "lengths vary": [(0, [0.1], [], [], []), (1_000_000, [0.2], [1.0], [], []),
                     (2_000_000, [0.3], [], [2.0], [1.0, 2.0]),
                     (3_000_000, [0.4], [1.0], [], []), (4_000_000, [0.5], [], [], [])],
    "no points": [],
}


@pytest.mark.parametrize("case", sorted(TRAJECTORY_CASES))
def test_trajectory_decoder_agrees_with_mcap_ros2_in_both_byte_orders(case):
    points = TRAJECTORY_CASES[case]
    joints = ("base_joint", "shoulder_joint")
    stamp_ns = 1_765_000_000_123_456_789
    little = encode_joint_trajectory(stamp_ns, joints, points)
    assert little == ENCODERS[JOINT_TRAJECTORY_TYPE]({
        "header": {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}, "frame_id": ""},
        "joint_names": list(joints), "points": _points_dict(points)})
    from mcap.records import Schema
    definition = _definition(JOINT_TRAJECTORY_TYPE)
    reference = DecoderFactory().decoder_for("cdr", Schema(id=1, name=JOINT_TRAJECTORY_TYPE, encoding="ros2msg",
                                                           data=definition.text.encode()))(little)
    for payload in (little, encode_joint_trajectory(stamp_ns, joints, points, little_endian=False)):
        ours = decode_joint_trajectory(payload)
        assert ours.stamp_ns == stamp_ns and ours.joint_names == joints == tuple(reference.joint_names)
        np.testing.assert_array_equal(ours.times_ns, [p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec
                                                      for p in reference.points])
        for name in ("positions", "velocities", "accelerations"):
            assert _as_rows(getattr(ours, name)) == [list(getattr(p, name)) for p in reference.points], name


def test_the_trajectory_fast_path_gives_what_the_point_walk_gives():
    """31,000 uniform points take the gathered path; one odd point in the middle forces the walk."""
    count = 31_000
    points = [(k * DT_NS, [0.35 * math.sin(k * 1e-3)], [0.1], [0.2], []) for k in range(count)]
    fast = decode_joint_trajectory(encode_joint_trajectory(0, ["j"], points))
    points[count // 2] = (points[count // 2][0], [7.0], [], [], [])
    walked = decode_joint_trajectory(encode_joint_trajectory(0, ["j"], points))
    assert isinstance(fast.positions, np.ndarray) and fast.positions.shape == (count, 1)
    assert isinstance(walked.velocities, list)  # lengths vary: one array per point
    expected = np.array([p[1] for p in points])
    expected[count // 2] = 0.35 * math.sin(count // 2 * 1e-3)
    np.testing.assert_array_equal(fast.positions, expected)
    np.testing.assert_array_equal(fast.times_ns, walked.times_ns)
    np.testing.assert_array_equal(walked.positions[count // 2], [7.0])


def test_malformed_trajectories_are_refused_in_one_line():
    good = encode_joint_trajectory(0, ["j"], [(k, [0.1], [0.2], [], []) for k in range(4)])
    for payload in (b"\x00", b"\x00\x07" + good[2:], good[:-3], good[:20], good[:-40],
                    zstandard.ZstdCompressor().compress(good)):
        with pytest.raises(ValueError) as caught:
            decode_joint_trajectory(payload)
        assert "\n" not in str(caught.value)


# --------------------------------------------------------------------------------------------
# A raw bag scores like the controller state of the same trial


@pytest.fixture(scope="module")
def ours_square_trial() -> Trial:
    return ours_trial("square", 12.0)


def _shifted_pwm(pwm: np.ndarray) -> np.ndarray:
    """The command in force at each sample: the previous sample's (PWM 0 before the first)."""
    return np.concatenate(([0.0], pwm[:-1]))


def test_a_raw_bag_scores_like_the_controller_state_of_the_same_trial(tmp_path, ours_square_trial):
    """Same trial, recorded both ways. RMS_e, IAE and the steps agree exactly (same positions,
    same reference samples, same stamps); RMS_PWM is that of the command in force at each
    state, i.e. shifted by one sample, so it agrees to 1e-3 relative over a 12 s trial."""
    raw = write_raw_bag(tmp_path / "vendor_style", trial_messages(ours_square_trial), message_compression="zstd")
    ours = write_controller_state_bag(tmp_path, "ours", ours_square_trial)
    series = _raw(raw)
    np.testing.assert_array_equal(series["reference"], ours_square_trial.reference)
    np.testing.assert_array_equal(series["position"], ours_square_trial.position)
    np.testing.assert_array_equal(series["pwm"], _shifted_pwm(ours_square_trial.pwm))
    assert series.origin.stamp_origin_ns == 0 and series.joint == JOINT and series.origin.joints == QARM_JOINTS

    expected = bag_metrics(ours, with_steps=True)
    got = metrics.trial_metrics(series["stamp"], series["reference"], series["position"], series["pwm"],
                                with_steps=True)
    assert got.rms_error_deg == pytest.approx(expected.rms_error_deg, rel=1e-12)
    assert got.iae_deg_s == pytest.approx(expected.iae_deg_s, rel=1e-12)
    assert got.rms_pwm == pytest.approx(expected.rms_pwm, rel=1e-3)
    assert got.rms_pwm == metrics.rms(_shifted_pwm(ours_square_trial.pwm))
    assert got.sat_frac == pytest.approx(expected.sat_frac, abs=2 / len(series))
    for name in ("step_times_s", "amplitudes_deg", "overshoot_pct", "settling_time_s"):
        np.testing.assert_array_equal(getattr(got.steps, name), getattr(expected.steps, name))
    assert expected.steps.step_count == 3 and expected.rms_error_deg > 1.0  # a real square trial


@pytest.mark.parametrize("codec", ["zstd", "lz4"])
@pytest.mark.parametrize("metadata", [True, False], ids=["metadata", "no_metadata"])
def test_messages_compressed_one_by_one_are_read(tmp_path, ours_square_trial, codec, metadata):
    """`ros2 bag record --compression-mode message`: every payload a whole frame. Decided by
    metadata.yaml when there is one, by the frame magic when not."""
    messages = trial_messages(ours_square_trial)
    plain = _raw(write_raw_bag(tmp_path / "plain", messages))
    bag = write_raw_bag(tmp_path / "packed", messages, message_compression=codec, metadata=metadata,
                        chunk_compression="none")
    first_payload = (bag / "packed_0.mcap").read_bytes()
    assert {"zstd": b"\x28\xb5\x2f\xfd", "lz4": b"\x04\x22\x4d\x18"}[codec] in first_payload
    packed = _raw(bag)
    for name in plain.fields:
        np.testing.assert_array_equal(packed[name], plain[name], err_msg=name)


@pytest.mark.parametrize("metadata", [True, False], ids=["metadata", "no_metadata"])
def test_a_controller_state_bag_compressed_per_message_is_read(tmp_path, metadata):
    """The case that failed with 'CDR encapsulation 0x28b5 is not plain CDR'."""
    signals = state_bags.smooth_trial(2.0)
    rows = state_bags.as_rows([signals])
    dims = state_bags.state_dims(("shoulder_joint",), state_bags.FIELDS)
    folder = tmp_path / "packed"
    folder.mkdir()
    file = folder / "packed_0.mcap"
    with open(file, "wb") as stream:
        writer = McapWriter(stream, compression=CompressionType.NONE)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(MULTIARRAY_TYPE, "ros2msg", state_bags.float64_multiarray_schema().encode())
        channel = writer.register_channel("/controller_state", "cdr", schema)
        for row in rows:
            payload = state_bags.encode_float64_multiarray(dims, 0, row.ravel().tolist())
            log_time = int(round(row[0, 0] * 1e9))
            writer.add_message(channel, log_time, zstandard.ZstdCompressor().compress(payload), log_time)
        writer.finish()
    if metadata:
        state_bags.write_metadata(folder, [file], rows.shape[0])
        path = folder / "metadata.yaml"
        path.write_text(path.read_text().replace("compression_format: ''", "compression_format: zstd")
                        .replace("compression_mode: ''", "compression_mode: MESSAGE"))
        assert "compression_mode: MESSAGE" in path.read_text()
    series = read_controller_state(folder)
    for name in state_bags.FIELDS:
        np.testing.assert_array_equal(series[name], signals[name], err_msg=name)


def test_a_payload_that_is_not_plain_cdr_names_compression_as_a_cause(tmp_path, ours_square_trial):
    import bz2

    messages = trial_messages(ours_square_trial)[:50]
    folder = write_raw_bag(tmp_path / "bz2", messages, metadata=False)
    with pytest.raises(BagError) as caught:
        # a format the reader does not know: rewrite the bag with bz2 payloads
        bag = tmp_path / "unknown"
        CODECS["bz2"] = bz2.compress
        try:
            write_raw_bag(bag, messages, message_compression="bz2", metadata=False)
        finally:
            del CODECS["bz2"]
        _raw(bag)
    message = str(caught.value)
    assert "not plain CDR" in message and "--compression-mode message" in message and "\n" not in message
    assert _raw(folder).fields  # the same messages uncompressed are fine
    # a metadata.yaml naming a format the reader cannot decompress is refused up front
    metadata = folder / "metadata.yaml"
    write_raw_bag(tmp_path / "meta", messages, message_compression="zstd")
    metadata.write_text((tmp_path / "meta" / "metadata.yaml").read_text().replace("zstd", "fake_comp")
                        .replace("meta_0.mcap", "bz2_0.mcap"))
    with pytest.raises(BagError, match="compressed with 'fake_comp'; readable: zstd, lz4"):
        _raw(folder)
    # and the controller-state reader says the same about such payloads
    with pytest.raises(BagError, match="--compression-mode message"):
        payload = bz2.compress(state_bags.encode_float64_multiarray(state_bags.state_dims(("j",), ("stamp",)), 0, [1.0]))
        read_controller_state(state_bags.write_payloads_mcap(tmp_path / "bz2_state.mcap", [payload]))


# --------------------------------------------------------------------------------------------
# How the reference, the stamps and the PWM are taken


def _states(stamps_ns, positions, *, joints=(JOINT,), latency_ns=STATE_LATENCY_NS) -> list[BagMessage]:
    return [BagMessage(STATE_TOPIC, stamp + latency_ns,
                       joint_state_message(stamp, joints, [q] * len(joints), [0.0] * len(joints)))
            for stamp, q in zip(stamps_ns, positions)]


def _reference(log_time_ns, times_ns, positions, *, stamp_ns=0, joints=(JOINT,)) -> BagMessage:
    return BagMessage(REFERENCE_TOPIC, log_time_ns,
                      trajectory_message(joints, times_ns, [[p] * len(joints) for p in positions], stamp_ns=stamp_ns))


def _bag_of(tmp_path, name, messages, topic_types=None) -> Path:
    return write_raw_bag(tmp_path / name, sorted(messages, key=lambda m: m.log_time_ns), topic_types=topic_types)


NO_PWM = {STATE_TOPIC: JOINT_STATE_TYPE, REFERENCE_TOPIC: JOINT_TRAJECTORY_TYPE}


def test_the_reference_is_sampled_as_the_controller_samples_it(tmp_path):
    """10 ms states from t = 1000 s. A 3-point trajectory with a zero stamp arrives at 1000.5 s:
    with neither commands nor controller state to say where the controller started it, it
    starts (τ = 0) at the first state logged after it, holds each point until the next and
    its last one after the end. A trajectory naming another joint at 1002 s is skipped (the
    controller refuses it) and the previous one kept. A setpoint at 1003 s holds from its
    arrival. A trajectory stamped 1003.995 s at 1004 s is sampled from its own stamp."""
    base = 1_000_000_000_000
    stamps = base + 10_000_000 * np.arange(600, dtype=np.int64)  # 1000 s to 1005.99 s
    second = 1_000_000_000
    messages = _states(stamps, np.zeros(stamps.size), latency_ns=0)
    messages += [
        _reference(base + second // 2, [0, second, 2 * second], [0.1, 0.2, 0.3]),
        _reference(base + 2 * second, [0], [9.0], joints=("elbow_joint",)),
        _reference(base + 3 * second, [0], [-0.1]),
        _reference(base + 4 * second, [0, 10_000_000], [0.5, 0.6], stamp_ns=base + 4 * second - 5_000_000),
    ]
    series = _raw(_bag_of(tmp_path, "references", messages, NO_PWM), pwm_topic=None)
    t = (series.origin.stamp_origin_ns - base) * 1e-9 + series["stamp"]  # back to seconds since 1000 s
    assert series.origin.stamp_origin_ns == base + second // 2  # states logged before the first reference are left out
    assert t.size == 550 and t[0] == pytest.approx(0.5)
    tau = t - 0.5
    expected = np.select(
        [t >= 4.0, t >= 3.0, tau < 1.0 - 1e-9, tau < 2.0 - 1e-9],
        [np.where(t - 3.995 < 0.01 - 1e-9, 0.5, 0.6), -0.1, 0.1, 0.2], 0.3)
    np.testing.assert_array_equal(series["reference"], expected)
    np.testing.assert_array_equal(series["error"], -expected)
    assert "pwm" not in series
    assert series.origin.notes == (
        f"{STATE_TOPIC}: scored 550 JointStates; left out 50 before the first reference started",
        f"{REFERENCE_TOPIC}: skipped a reference logged at 1002.000000 s, as the controller would: message lacks "
        "joint(s) shoulder_joint; it has: elbow_joint",
        f"{REFERENCE_TOPIC}: 1 unstamped reference(s) assumed to start at the first state logged after them: the "
        "bag has neither the controller state nor the commands to tell (--reference-start gives it)")


def test_repeated_and_unusable_states_are_left_out_and_said(tmp_path):
    stamps = 2_000_000 * np.arange(100, dtype=np.int64)
    messages = _states(stamps, 0.01 * np.arange(100))
    messages += _states(stamps[40:43], np.full(3, 7.0), latency_ns=STATE_LATENCY_NS + 1000)  # repeats: dropped
    other = int(stamps[50]) + 1  # a message of another joint only
    messages.append(BagMessage(STATE_TOPIC, other, joint_state_message(other, ("gripper_joint",), [1.0], [0.0])))
    messages.append(_reference(0, [0], [0.0]))
    series = _raw(_bag_of(tmp_path, "repeats", messages, NO_PWM), pwm_topic=None)
    np.testing.assert_array_equal(series["position"], 0.01 * np.arange(100))
    np.testing.assert_array_equal(series["stamp"], stamps * 1e-9)
    assert series.origin.notes == (f"{STATE_TOPIC}: scored 100 JointStates; left out 3 with a repeated stamp, "
                            f"1 without joint {JOINT}",)


def test_states_the_controller_refuses_are_left_out_and_counted_by_reason(tmp_path, capsys):
    """JointStates are checked with the controller's own JointSelector: a velocity array of the
    wrong length, more positions than names, a joint named twice, a NaN position are left out,
    counted by the controller's reason, in the notes, the printed output and metrics.md."""
    stamps = 2_000_000 * np.arange(100, dtype=np.int64)
    messages = _states(stamps, 0.01 * np.arange(100))
    odd = [  # (stamp between two good states, message)
        joint_state_message(0, (JOINT, "elbow_joint"), [9.0, 9.0], [0.0]),  # 2 names, 1 velocity
        joint_state_message(0, (JOINT, "elbow_joint"), [9.0, 9.0], [0.0]),
        joint_state_message(0, (JOINT,), [9.0, 9.0], [0.0]),  # more positions than names
        joint_state_message(0, (JOINT, JOINT), [9.0, 9.0], [0.0, 0.0]),  # the joint named twice
        joint_state_message(0, (JOINT,), [math.nan], [0.0]),  # NaN position
        joint_state_message(0, (JOINT,), [0.5], [math.inf]),  # inf velocity
    ]
    for k, message in enumerate(odd):
        stamp = int(stamps[10 + 10 * k]) + 1_000_000
        message["header"]["stamp"] = {"sec": stamp // 1_000_000_000, "nanosec": stamp % 1_000_000_000}
        messages.append(BagMessage(STATE_TOPIC, stamp + STATE_LATENCY_NS, message))
    messages.append(_reference(0, [0], [0.0]))
    bag = _bag_of(tmp_path, "refused_states", messages, NO_PWM)
    series = _raw(bag, pwm_topic=None)
    np.testing.assert_array_equal(series["position"], 0.01 * np.arange(100))  # none of the odd ones
    np.testing.assert_array_equal(series["stamp"], stamps * 1e-9)
    assert series.origin.notes == (
        f"{STATE_TOPIC}: scored 100 JointStates; left out 6 the controller refuses: 3 length_mismatch (arrays "
        "of mismatched length, e.g. 2 names but 2 positions and 1 velocities), 1 duplicate_joint (a joint "
        "named twice, e.g. message names joint(s) shoulder_joint more than once: shoulder_joint, "
        "shoulder_joint), 2 non_finite (a NaN or infinite position or velocity, e.g. non-finite position or "
        "velocity: q = [nan], q' = [0.])",)
    code, _, stderr = run_metrics([bag, "--state-topic", STATE_TOPIC, "--reference-topic", REFERENCE_TOPIC,
                            "--joint", JOINT, "--out", tmp_path / "out"], capsys)
    assert code == 0 and "left out 6 the controller refuses: 3 length_mismatch" in stderr
    assert "left out 6 the controller refuses: 3 length_mismatch" in (tmp_path / "out" / "metrics.md").read_text()


def test_more_positions_than_names_is_not_called_fewer(tmp_path):
    stamps = 2_000_000 * np.arange(10, dtype=np.int64)
    messages = [BagMessage(STATE_TOPIC, int(t) + STATE_LATENCY_NS, joint_state_message(int(t), (JOINT,), [0.1, 0.2],
                                                                                        [0.0]))
                for t in stamps]
    messages.append(_reference(0, [0], [0.0]))
    with pytest.raises(BagError) as refused:
        _raw(_bag_of(tmp_path, "more_positions", messages, NO_PWM), pwm_topic=None)
    message = str(refused.value)
    assert "fewer" not in message and f"no usable JointState on {STATE_TOPIC}" in message
    assert "10 length_mismatch (arrays of mismatched length, e.g. 1 names but 2 positions and 1 velocities)" in message


def test_states_with_efforts_of_another_length_are_refused_as_the_controller_does(tmp_path):
    stamps = 2_000_000 * np.arange(10, dtype=np.int64)
    messages = [BagMessage(STATE_TOPIC, int(t) + STATE_LATENCY_NS,
                           {**joint_state_message(int(t), (JOINT, "elbow_joint"), [0.1, 0.2], [0.0, 0.0]),
                            "effort": [1.0]})
                for t in stamps]
    messages.append(_reference(0, [0], [0.0]))
    with pytest.raises(BagError) as refused:
        _raw(_bag_of(tmp_path, "short_effort", messages, NO_PWM), pwm_topic=None)
    assert "10 length_mismatch (arrays of mismatched length, e.g. 2 names but 1 efforts)" in str(refused.value)


def test_states_whose_stamps_go_back_are_refused(tmp_path):
    # the driver's clock stepped back by 1 s after 50 states: sorting would interleave two runs
    stamps = 2_000_000 * np.arange(100, dtype=np.int64) + 5_000_000_000
    stamps[50:] -= 1_000_000_000
    log_times = 5_000_000_000 + 2_000_000 * np.arange(100, dtype=np.int64) + STATE_LATENCY_NS
    messages = [BagMessage(STATE_TOPIC, int(log), joint_state_message(int(stamp), (JOINT,), [0.1], [0.0]))
                for stamp, log in zip(stamps, log_times)]
    messages.append(_reference(0, [0], [0.0]))
    with pytest.raises(BagError) as refused:
        _raw(_bag_of(tmp_path, "clock_stepped_back", messages, NO_PWM), pwm_topic=None)
    message = str(refused.value)
    assert "clock_stepped_back" in message and STATE_TOPIC in message and "\n" not in message
    assert "1 time(s)" in message and "JointState 51" in message


def test_unstamped_states_are_timed_by_log_time(tmp_path):
    log_times = 1_700_000_000_000_000_000 + 2_000_000 * np.arange(50, dtype=np.int64)
    messages = [BagMessage(STATE_TOPIC, int(t), joint_state_message(0, (JOINT,), [0.1], [0.0])) for t in log_times]
    messages.append(_reference(int(log_times[0]) - 1, [0], [0.0]))
    series = _raw(_bag_of(tmp_path, "unstamped", messages, NO_PWM), pwm_topic=None)
    assert series.origin.stamp_origin_ns == log_times[0]
    np.testing.assert_allclose(series["stamp"], 0.002 * np.arange(50), rtol=0, atol=1e-15)
    assert any("unstamped" in note for note in series.origin.notes)


def _commands(stamps_ns, values, label, latency_ns=COMMAND_LATENCY_NS) -> list[BagMessage]:
    return [BagMessage(PWM_TOPIC, int(stamp) + latency_ns, command_message(v, label))
            for stamp, v in zip(stamps_ns, values)]


def test_the_pwm_is_the_latest_command_at_or_before_each_state(tmp_path):
    """Commands of 3 joints, at log times that do not follow the states one to one: each state
    gets the latest command logged at or before it (by log time), PWM 0 before the first."""
    stamps = 2_000_000 * np.arange(10, dtype=np.int64)
    joints = ("base_joint", JOINT, "elbow_joint")
    # A stamped setpoint applies from its log time (an unstamped one would start at the state the
    # first command answers, leaving out the first state).
    messages = _states(stamps, np.zeros(10), joints=joints) + [_reference(0, [0], [0.0], joints=joints, stamp_ns=1)]
    # states logged at 0.1, 2.1, 4.1, ... ms; commands at 2.3, 4.3, 5.0 (two between the same
    # states), 8.3, 10.3 and 16.3 ms (none between 10.3 and 16.3)
    command_times = np.array([2_000_000, 4_000_000, 4_700_000, 8_000_000, 10_000_000, 16_000_000], dtype=np.int64)
    values = [[9.0, 0.1 * k, -9.0] for k in range(1, 7)]
    messages += _commands(command_times, values, ",".join(joints))
    series = _raw(_bag_of(tmp_path, "commands", messages))
    state_logs = stamps + STATE_LATENCY_NS
    latest = np.searchsorted(command_times + COMMAND_LATENCY_NS, state_logs, side="right") - 1
    np.testing.assert_array_equal(series["pwm"], np.where(latest >= 0, 0.1 * (latest + 1), 0.0))
    assert series["pwm"].tolist()[:6] == pytest.approx([0.0, 0.0, 0.1, 0.3, 0.3, 0.4], rel=0, abs=1e-15)
    assert any("PWM 0 for the 2 state(s) before the first command" in note for note in series.origin.notes)


def test_the_pwm_joint_comes_from_the_label_then_pwm_joints_then_a_single_value(tmp_path):
    stamps = 2_000_000 * np.arange(5, dtype=np.int64)
    base = _states(stamps, np.zeros(5)) + [_reference(0, [0], [0.0])]

    def bag(name, values, label):
        return _bag_of(tmp_path, name, base + _commands(stamps, [values] * 5, label))

    # the label names the joints, as our controller writes it
    assert set(_raw(bag("label", [0.1, 0.2], f"elbow_joint, {JOINT}"))["pwm"][1:]) == {0.2}
    # no label: --pwm-joints says which value is which
    unlabelled = bag("unlabelled", [0.1, 0.2], None)
    assert set(_raw(unlabelled, pwm_joints=[JOINT, "elbow_joint"])["pwm"][1:]) == {0.1}
    with pytest.raises(BagError, match=r"carry 2 values and their layout \(no dim\[0\]\.label\) does not name "
                                       r"joint 'shoulder_joint'; say which value is which with --pwm-joints"):
        _raw(unlabelled)
    with pytest.raises(BagError, match="--pwm-joints names 3 joint"):
        _raw(unlabelled, pwm_joints=[JOINT, "a", "b"])
    with pytest.raises(BagError, match="does not name joint 'shoulder_joint'"):
        _raw(unlabelled, pwm_joints=["a", "b"])
    # one value: it is the joint's, whatever the label says (and a note says so)
    single = _raw(bag("single", [0.4], "duty"))
    assert set(single["pwm"][1:]) == {0.4}
    assert any("label 'duty' does not name shoulder_joint" in note for note in single.origin.notes)


# --------------------------------------------------------------------------------------------
# Wall-clock stamps: IAE's sample period from integer nanoseconds


def test_wall_clock_stamps_give_the_iae_of_stamps_from_zero():
    """A trial stamped at 1.8e9 s (the wall clock) and the same trial stamped from 0: float64
    seconds at 1.8e9 s resolve 2.4e-7 s, which biases dt = median(diff(t)) and so IAE by about
    5e-5 relative; seconds since the first stamp, subtracted in integers, do not."""
    rng = np.random.default_rng(3)
    n = 31_000
    from_zero = 2_000_000 * np.arange(n, dtype=np.int64) + rng.integers(-20_000, 20_000, n)  # ±20 µs jitter
    from_zero[0] = 0
    wall_clock = from_zero + 1_800_000_000_123_456_789
    reference = 0.35 * np.sin(2 * np.pi * 0.1 * from_zero * 1e-9)
    position = reference - 0.01 * np.cos(2 * np.pi * 0.3 * from_zero * 1e-9)
    pwm = np.zeros(n)
    exact = metrics.trial_metrics(metrics.elapsed_seconds(from_zero), reference, position, pwm)
    shifted = metrics.trial_metrics(metrics.elapsed_seconds(wall_clock), reference, position, pwm)
    assert shifted.iae_deg_s == pytest.approx(exact.iae_deg_s, rel=1e-12, abs=0)
    naive = metrics.trial_metrics(wall_clock * 1e-9, reference, position, pwm)
    assert abs(naive.iae_deg_s / exact.iae_deg_s - 1) > 1e-5  # the bias the integer path removes


def test_a_wall_clock_stamped_bag_gives_the_iae_of_the_same_bag_stamped_from_zero(tmp_path, ours_square_trial):
    wall = 1_800_000_000_123_456_789
    from_zero = bag_metrics_raw(write_raw_bag(tmp_path / "zero", trial_messages(ours_square_trial)))
    from_wall = bag_metrics_raw(write_raw_bag(tmp_path / "wall", trial_messages(ours_square_trial.shifted(wall))))
    assert from_wall.iae_deg_s == pytest.approx(from_zero.iae_deg_s, rel=1e-12, abs=0)
    assert from_wall.rms_error_deg == from_zero.rms_error_deg


def bag_metrics_raw(bag: Path) -> metrics.TrialMetrics:
    series = _raw(bag)
    return metrics.trial_metrics(series["stamp"], series["reference"], series["position"], series["pwm"])


# --------------------------------------------------------------------------------------------
# The command


@pytest.fixture(scope="module")
def sine_bags(tmp_path_factory):
    """Ours (gaussian kernel, controller state) and the vendor's (PD, raw topics) on one sine."""
    where = tmp_path_factory.mktemp("sine")
    ours = write_controller_state_bag(where, "ours", ours_trial("sine", 12.0))
    vendor = write_raw_bag(where / "vendor", trial_messages(vendor_trial("sine", 12.0)), message_compression="zstd")
    return ours, vendor


def test_our_bag_and_a_vendor_bag_land_in_one_table_with_imp_against_the_baseline(tmp_path, capsys, sine_bags):
    ours, vendor = sine_bags
    out = tmp_path / "out"
    code, stdout, stderr = run_metrics([ours, vendor, *RAW_OPTIONS, "--joint", JOINT, "--baseline", "vendor",
                                 "--out", out], capsys)
    assert code == 0, stderr
    assert f"metrics: {ours}: no {STATE_TOPIC}; scoring its /controller_state instead" in stderr.splitlines()
    assert "Imp relative to vendor" in stdout
    rows = {row["controller"]: row for row in read_csv(out / "smooth.csv")}
    assert list(rows) == ["ours", "vendor"]
    ours_metrics = bag_metrics(ours, with_steps=False)
    vendor_series = _raw(vendor)
    vendor_metrics = metrics.trial_metrics(vendor_series["stamp"], vendor_series["reference"],
                                           vendor_series["position"], vendor_series["pwm"])
    assert float(rows["ours"]["rms_e_deg"]) == ours_metrics.rms_error_deg
    assert float(rows["vendor"]["rms_e_deg"]) == vendor_metrics.rms_error_deg
    assert float(rows["vendor"]["rms_pwm"]) == vendor_metrics.rms_pwm
    assert float(rows["vendor"]["imp_pct"]) == 0.0
    assert float(rows["ours"]["imp_pct"]) == pytest.approx(
        100 * (1 - ours_metrics.rms_error_deg / vendor_metrics.rms_error_deg), rel=1e-12)
    assert float(rows["ours"]["imp_pct"]) > 50  # the model-based controller tracks a sine far better than PD
    markdown = (out / "metrics.md").read_text()
    assert f"| vendor | `{vendor}` | {STATE_TOPIC} + {REFERENCE_TOPIC} + {PWM_TOPIC} |" in markdown
    assert f"| ours | `{ours}` | /controller_state |" in markdown


def test_without_the_pwm_topic_rms_pwm_is_not_recorded_rather_than_invented(tmp_path, capsys, sine_bags):
    _, vendor = sine_bags
    out = tmp_path / "out"
    code, stdout, stderr = run_metrics([vendor, "--state-topic", STATE_TOPIC, "--reference-topic", REFERENCE_TOPIC,
                                 "--joint", JOINT, "--out", out], capsys)
    assert code == 0, stderr
    (row,) = read_csv(out / "smooth.csv")
    assert row["rms_pwm"] == "NaN" and float(row["rms_e_deg"]) > 0
    table_line = next(line for line in stdout.splitlines() if line.startswith("vendor"))
    assert table_line.split()[-1] == "–"
    markdown = (out / "metrics.md").read_text()
    assert "| –" in markdown and "–: not recorded (the bag has no PWM topic)." in markdown


def test_steps_writes_the_per_step_table(tmp_path, capsys, ours_square_trial):
    ours = write_controller_state_bag(tmp_path, "ours", ours_square_trial)
    vendor_run = vendor_trial("square", 12.0).shifted(1_765_000_000_000_000_000)  # stamped by the wall clock
    vendor = write_raw_bag(tmp_path / "vendor", trial_messages(vendor_run), message_compression="lz4")
    out = tmp_path / "out"
    code, stdout, stderr = run_metrics([ours, vendor, *RAW_OPTIONS, "--joint", JOINT, "--steps", "--out", out], capsys)
    assert code == 0, stderr
    assert "per-step response of square-reference trials" in stdout
    rows = read_csv(out / "steps.csv")
    assert [column.key for column in STEP_COLUMNS] == list(rows[0])
    assert [(row["trial"], row["step"]) for row in rows] == [("ours", "1"), ("ours", "2"), ("ours", "3"),
                                                             ("vendor", "1"), ("vendor", "2"), ("vendor", "3")]
    expected = bag_metrics(ours, with_steps=True).steps
    ours_rows = rows[:3]
    np.testing.assert_array_equal([float(row["overshoot_pct"]) for row in ours_rows], expected.overshoot_pct)
    np.testing.assert_array_equal([float(row["settling_s"]) for row in ours_rows], expected.settling_time_s)
    np.testing.assert_array_equal([float(row["amplitude_deg"]) for row in ours_rows], expected.amplitudes_deg)
    # step times from each bag's first sample: the wall-clock bag's steps are at 1, 6 and 11 s too
    assert [float(row["step_time_s"]) for row in rows] == pytest.approx([1.0, 6.0, 11.0] * 2, abs=1e-9)
    assert "### per-step response" in (out / "metrics.md").read_text()
    # a smooth bag alone: no steps to list, said in one line, no steps.csv
    sine = write_controller_state_bag(tmp_path, "sine", ours_trial("sine", 2.0))
    code, _, stderr = run_metrics([sine, "--steps", "--out", tmp_path / "smooth"], capsys)
    assert code == 0 and "no square-reference bag, so no per-step table" in stderr
    assert not (tmp_path / "smooth" / "steps.csv").exists()


def test_a_missing_raw_topic_is_named_with_the_topics_the_bag_has(tmp_path, capsys, ours_square_trial):
    messages = trial_messages(ours_square_trial)[:200]
    no_pwm = write_raw_bag(tmp_path / "no_pwm", [m for m in messages if m.topic != PWM_TOPIC], topic_types=NO_PWM)
    code, _, stderr = run_metrics([no_pwm, *RAW_OPTIONS, "--out", tmp_path / "out"], capsys)
    _one_line_exit_2(code, stderr, f"no topic {PWM_TOPIC}", f"{STATE_TOPIC} ({JOINT_STATE_TYPE})",
                     f"{REFERENCE_TOPIC} ({JOINT_TRAJECTORY_TYPE})")
    code, _, stderr = run_metrics([no_pwm, *RAW_OPTIONS[:2], "--reference-topic", "/qarm/reference",
                            "--out", tmp_path / "out"], capsys)
    _one_line_exit_2(code, stderr, "no topic /qarm/reference", "did you mean --reference-topic /reference?")
    with pytest.raises(MissingTopic) as caught:
        _raw(no_pwm, pwm_topic="/pwm")
    assert caught.value.topic == "/pwm" and set(caught.value.found_topics) == {STATE_TOPIC, REFERENCE_TOPIC}
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["talker", "wbag", "multiple_files", "cdr_test"])
def test_real_rosbag2_bags_name_the_missing_state_topic_and_list_theirs(name, tmp_path, capsys):
    """None of rosbag2's own bags holds JointState (see their README)."""
    bag = FIXTURES / name
    listed = topics(bag)
    assert JOINT_STATE_TYPE not in listed.values()
    code, _, stderr = run_metrics([bag, *RAW_OPTIONS, "--out", tmp_path / "out"], capsys)
    _one_line_exit_2(code, stderr, f"no topic {STATE_TOPIC}", *listed)


def test_without_joint_the_joints_the_reference_names_are_scored(tmp_path, capsys, ours_square_trial):
    """The QArm's states carry five joints, the reference one: without --joint that one is
    scored (as with --joint); a joint not in the states, or a reference naming none of them,
    is one line."""
    bag = write_raw_bag(tmp_path / "qarm", trial_messages(ours_square_trial)[:300])
    code, _, stderr = run_metrics([bag, *RAW_OPTIONS, "--out", tmp_path / "all"], capsys)
    assert code == 0, stderr
    code, _, stderr = run_metrics([bag, *RAW_OPTIONS, "--joint", JOINT, "--out", tmp_path / "one"], capsys)
    assert code == 0, stderr
    tables = {path.name: path.read_text() for path in (tmp_path / "all").glob("*.csv")}
    assert tables and tables == {path.name: path.read_text() for path in (tmp_path / "one").glob("*.csv")}
    assert f"| qarm | `{bag}` | {STATE_TOPIC} + {REFERENCE_TOPIC} + {PWM_TOPIC} | smooth | {JOINT} |" in \
        (tmp_path / "all" / "metrics.md").read_text()
    code, _, stderr = run_metrics([bag, *RAW_OPTIONS, "--joint", "wrist", "--out", tmp_path / "out"], capsys)
    _one_line_exit_2(code, stderr, f"no joint 'wrist' in {STATE_TOPIC}; its joints: {', '.join(QARM_JOINTS)}")
    other = trial_messages(ours_square_trial)[:300]
    other[0] = _reference(other[0].log_time_ns, [0], [0.0], joints=("tool_joint",))
    code, _, stderr = run_metrics([write_raw_bag(tmp_path / "other", other), *RAW_OPTIONS, "--out", tmp_path / "out"],
                           capsys)
    _one_line_exit_2(code, stderr, f"no reference on {REFERENCE_TOPIC} names a joint of {STATE_TOPIC} "
                                   f"({', '.join(QARM_JOINTS)}); choose one with --joint")


def test_the_raw_options_go_together(tmp_path, capsys):
    bag = tmp_path / "never_read"
    for argv, needle in (
            (["--reference-topic", "/r"], "--reference-topic needs --state-topic"),
            (["--pwm-topic", "/p"], "--pwm-topic needs --state-topic"),
            (["--state-topic", "/s"], "--state-topic needs --reference-topic"),
            (["--state-topic", "/s", "--reference-topic", "/r", "--pwm-joints", "a,b"],
             "--pwm-joints needs --pwm-topic"),
    ):
        code, _, stderr = run_metrics([bag, *argv], capsys)
        _one_line_exit_2(code, stderr, needle)
    code, _, stderr = run_metrics([bag, "--state-topic", "/s", "--reference-topic", "/s"], capsys)
    assert code == 2  # the bag is missing: named first
    with pytest.raises(BagError, match="must differ"):
        read_raw_trial(tmp_path, state_topic="/s", reference_topic="/s")


def test_a_report_of_raw_bags_is_written_also_without_pwm(tmp_path, capsys, sine_bags):
    ours, vendor = sine_bags
    report = tmp_path / "report"
    code, _, stderr = run_metrics([ours, vendor, "--state-topic", STATE_TOPIC, "--reference-topic", REFERENCE_TOPIC,
                            "--joint", JOINT, "--out", tmp_path / "out", "--report", report], capsys)
    assert code == 0, stderr
    assert (report / "report.html").is_file() and any((report / "figures").iterdir())
    assert "vendor" in (report / "report.md").read_text()


# --------------------------------------------------------------------------------------------
# An unstamped reference starts where the controller started it


IDLE_STATES = 1250  # 2.5 s of 2 ms states before the controller's first step
START_BASE_NS = 1_000 * 1_000_000_000  # the states' clock: from 1000 s
CONTROLLER_STATE_TOPIC_NAME = "/controller_state"
WITH_STEPS = {**TOPIC_TYPES, CONTROLLER_STATE_TOPIC_NAME: MULTIARRAY_TYPE}


def controller_state_message(joints, rows: np.ndarray) -> dict:
    """One control step of our controller: rows (n joints, F fields) in STATE_FIELDS order."""
    n, fields = rows.shape
    return {"layout": {"dim": [{"label": ",".join(joints), "size": n, "stride": n * fields},
                               {"label": ",".join(STATE_FIELDS), "size": fields, "stride": fields}],
                       "data_offset": 0},
            "data": rows.ravel().tolist()}


def late_start_messages(trials: dict[str, Trial], *, idle: int = IDLE_STATES, from_sample: int = 0,
                        commands=True, steps=True, period_ns: int = DT_NS) -> list[BagMessage]:
    """The driver's states from 1000 s, the unstamped reference logged with the first of them,
    and a controller that starts `idle` states later (it waited for the driver): its commands
    and, with `steps`, its controller_state from then on, each the sample of `trials` (one per
    joint, same length) that its offline run made, the joints held before. `from_sample`: the
    recording begins that many samples into the trial (a recorder that joined late: idle 0);
    `period_ns`: the states' period."""
    joints = tuple(trials)
    first = next(iter(trials.values()))
    count = first.stamps_ns.size - from_sample
    stamps = START_BASE_NS + period_ns * np.arange(idle + count, dtype=np.int64)
    times_ns, _, _, _ = first.reference_points
    positions = np.stack([t.reference_points[1] for t in trials.values()], axis=1)
    velocities = np.stack([t.reference_points[2] for t in trials.values()], axis=1)
    accelerations = np.stack([t.reference_points[3] for t in trials.values()], axis=1)
    messages = [BagMessage(REFERENCE_TOPIC, int(stamps[0]) + 50_000,
                           trajectory_message(joints, times_ns, positions, velocities, accelerations))]
    for k, stamp in enumerate(stamps.tolist()):
        sample = k - idle + from_sample
        held = sample < from_sample
        position = [t.position[0] if held else t.position[sample] for t in trials.values()]
        velocity = [0.0 if held else t.velocity[sample] for t in trials.values()]
        messages.append(BagMessage(STATE_TOPIC, stamp + STATE_LATENCY_NS,
                                   joint_state_message(stamp, joints, position, velocity)))
        if held:
            continue
        if commands:
            messages.append(BagMessage(PWM_TOPIC, stamp + COMMAND_LATENCY_NS,
                                       command_message([t.pwm[sample] for t in trials.values()], ",".join(joints))))
        if steps:
            rows = np.array([[_state_field(t, name, sample, stamp) for name in STATE_FIELDS] for t in trials.values()])
            messages.append(BagMessage(CONTROLLER_STATE_TOPIC_NAME, stamp + COMMAND_LATENCY_NS + 1000,
                                       controller_state_message(joints, rows)))
    return messages


def _state_field(trial: Trial, name: str, k: int, stamp_ns: int) -> float:
    values = {"stamp": stamp_ns * 1e-9, "reference": trial.reference[k],
              "reference_velocity": trial.reference_velocity[k], "position": trial.position[k],
              "velocity": trial.velocity[k], "error": trial.position[k] - trial.reference[k], "pwm": trial.pwm[k]}
    return float(values.get(name, 0.0))


def write_with_bag_writer(folder: Path, messages: list[BagMessage], topic_types) -> Path:
    """`messages` of the `topic_types` ({topic: type}; others are not recorded) as our recorder
    writes a bag: the package's BagWriter, CDR by mcap_ros2."""
    with BagWriter(folder, compression="zstd") as bag:
        channels = {topic: bag.add_topic(topic, type_name, QOS) for topic, type_name in topic_types.items()}
        for item in sorted((m for m in messages if m.topic in topic_types), key=lambda m: m.log_time_ns):
            payload = ENCODERS[topic_types[item.topic]](item.message)
            bag.write(channels[item.topic], payload, int(item.log_time_ns), int(item.log_time_ns))
    return folder


@pytest.fixture(scope="module")
def sine_trial() -> Trial:
    return ours_trial("sine", 12.0)


def _controller_scores(tmp_path, name, trials: dict[str, Trial]) -> dict[str, metrics.TrialMetrics]:
    """What the controller state of the same run scores, per joint (the reference it used)."""
    bag = write_with_bag_writer(tmp_path / name, late_start_messages(trials, commands=False),
                                {CONTROLLER_STATE_TOPIC_NAME: MULTIARRAY_TYPE, STATE_TOPIC: JOINT_STATE_TYPE})
    return {joint: bag_metrics(bag, joint=joint, with_steps=False) for joint in trials}


@pytest.mark.parametrize("evidence", ["controller_state", "commands"])
def test_an_unstamped_reference_logged_seconds_before_the_first_command_starts_at_it(
        tmp_path, ours_square_trial, evidence):
    """The reference is logged 2.5 s before the controller's first step (it waited for the
    driver's states). Its start, from the controller state or else from the first command, is
    the state that first step answered: the rebuilt reference is the one the controller used,
    sample for sample, the idle states before are left out, and the score is the controller
    state's. The old rule (the first state logged after the reference) scored it 2.5 s late."""
    trials = {JOINT: ours_square_trial}
    with_steps = evidence == "controller_state"
    messages = late_start_messages(trials, steps=with_steps, commands=not with_steps)
    topic_types = {**NO_PWM, CONTROLLER_STATE_TOPIC_NAME: MULTIARRAY_TYPE} if with_steps else TOPIC_TYPES
    bag = write_with_bag_writer(tmp_path / "late_start", messages, topic_types)
    series = _raw(bag, pwm_topic=PWM_TOPIC if evidence == "commands" else None)
    np.testing.assert_array_equal(series["reference"], ours_square_trial.reference)
    np.testing.assert_array_equal(series["position"], ours_square_trial.position)
    assert series.origin.stamp_origin_ns == START_BASE_NS + IDLE_STATES * DT_NS
    source = "the controller state" if evidence == "controller_state" else "the first command"
    assert f"{REFERENCE_TOPIC}: 1 unstamped reference(s) started at the controller's first step with them (1 from " \
           f"{source}); the first 2.500 s after the first state logged after it" in series.origin.notes
    assert any(f"left out {IDLE_STATES} before the first reference started" in note for note in series.origin.notes)

    expected = _controller_scores(tmp_path, "ours", trials)[JOINT]
    got = metrics.trial_metrics(series["stamp"], series["reference"], series["position"], None)
    assert got.rms_error_deg == pytest.approx(expected.rms_error_deg, rel=1e-12)
    # (IAE's dt: the controller state's stamps are seconds from 1000 s in float64, the states' integer ns)
    assert got.iae_deg_s == pytest.approx(expected.iae_deg_s, rel=1e-9)
    assert expected.rms_error_deg > 1.0  # a real square trial, not a flat line


def test_a_recorder_that_joined_late_finds_the_start_from_the_recorded_reference(tmp_path, sine_trial):
    """The controller started the reference 3.1 s before the recording began (the recorder met
    it late): the bag's first state is mid-wave, and the start lies before the bag. The
    controller state's recorded reference gives it: the rebuilt reference is the one used."""
    late = 1550
    trials = {JOINT: sine_trial}
    bag = write_with_bag_writer(tmp_path / "late_recorder", late_start_messages(trials, idle=0, from_sample=late),
                                WITH_STEPS)
    series = _raw(bag)
    np.testing.assert_array_equal(series["reference"], sine_trial.reference[late:])
    assert np.ptp(series["reference"]) > 0.5  # the wave itself


def test_a_late_recorder_of_a_200_hz_driver_finds_the_start_between_two_points(tmp_path):
    """A 200 Hz driver (5 ms states) on a 500 Hz reference (2 ms points): the controller started
    the reference at a state 3.0002 s before the recording began, so the first change the bag
    shows came up to a point interval after the point it holds. The start found reproduces the
    recorded reference at every state, not one point early on every other."""
    period_ns, late_ns = 5_000_000, 3_000_200_000
    study = _study("sine", 8.0)
    times_ns = DT_NS * np.arange(4000, dtype=np.int64)
    q_ref, qd_ref, qdd_ref = sample(study.trials()[0].reference, times_ns * 1e-9)
    trajectory = SampledTrajectory(times_ns, q_ref[:, None], qd_ref[:, None], qdd_ref[:, None])
    t0 = START_BASE_NS - late_ns  # a state stamp before the bag's first
    stamps = START_BASE_NS + period_ns * np.arange(1000, dtype=np.int64)
    reference = np.array([trajectory.at(int(stamp) - t0)[0][0] for stamp in stamps])
    trial = Trial(stamps - START_BASE_NS, reference + 1e-3, np.zeros(stamps.size), np.zeros(stamps.size), reference,
                  np.zeros(stamps.size), (times_ns, q_ref, qd_ref, qdd_ref))
    messages = late_start_messages({JOINT: trial}, idle=0, period_ns=period_ns)
    series = _raw(write_with_bag_writer(tmp_path / "late", messages, WITH_STEPS))
    np.testing.assert_array_equal(series["reference"], reference)


def test_every_joint_of_an_arm_starts_where_the_controller_started(tmp_path, ours_square_trial, sine_trial):
    """Two joints on one reference, the controller starting 2.5 s after it was logged: each
    joint's raw score is its controller-state score (from the controller state, or from the
    first command when the bag has none)."""
    trials = {"base_joint": ours_square_trial, JOINT: sine_trial}
    expected = _controller_scores(tmp_path, "ours", trials)
    with_steps = write_with_bag_writer(tmp_path / "arm_steps", late_start_messages(trials), WITH_STEPS)
    commands_only = write_with_bag_writer(tmp_path / "arm_commands", late_start_messages(trials, steps=False),
                                          TOPIC_TYPES)
    for bag in (with_steps, commands_only):
        for joint, trial in trials.items():
            series = _raw(bag, joint=joint)
            np.testing.assert_array_equal(series["reference"], trial.reference)
            got = metrics.trial_metrics(series["stamp"], series["reference"], series["position"], None)
            assert got.rms_error_deg == pytest.approx(expected[joint].rms_error_deg, rel=1e-12), (bag.name, joint)


def test_reference_start_gives_the_start_of_another_controllers_bag(tmp_path, ours_square_trial, capsys):
    """A bag with neither the controller state nor the commands: the start is assumed (and said)
    at the first state after the reference, and --reference-start 2.5 (seconds from the first
    JointState) puts it where the controller started it."""
    trials = {JOINT: ours_square_trial}
    bag = write_with_bag_writer(tmp_path / "vendor", late_start_messages(trials, commands=False, steps=False), NO_PWM)
    expected = _controller_scores(tmp_path, "ours", trials)[JOINT]
    options = ["--state-topic", STATE_TOPIC, "--reference-topic", REFERENCE_TOPIC, "--joint", JOINT]
    code, _, stderr = run_metrics([bag, *options, "--out", tmp_path / "assumed"], capsys)
    assert code == 0 and "1 unstamped reference(s) assumed to start at the first state logged after them" in stderr
    code, _, stderr = run_metrics([bag, *options, "--reference-start", "2.5", "--out", tmp_path / "given"], capsys)
    assert code == 0, stderr
    (row,) = read_csv(tmp_path / "given" / "square.csv")
    assert float(row["rms_e_deg"]) == pytest.approx(expected.rms_error_deg, rel=1e-12)
    (assumed,) = read_csv(tmp_path / "assumed" / "square.csv")
    assert float(assumed["rms_e_deg"]) > 2 * expected.rms_error_deg  # 2.5 s late
    with pytest.raises(SystemExit, match="2"):
        run_metrics([bag, *options, "--reference-start", "nan"], capsys)
    assert "--reference-start: must be a finite number, got nan" in capsys.readouterr().err


def test_a_bag_of_several_joints_is_scored_on_each_and_the_whole_arm(tmp_path, capsys, ours_square_trial, sine_trial):
    """Without --joint the raw topics of a two-joint arm make a table per joint, each row its
    controller-state score, and before them the whole arm's (as the 4-DOF study makes it); the
    Bags table has a row per joint. The same bag scored from its controller state gives the same
    tables."""
    trials = {"base_joint": ours_square_trial, JOINT: sine_trial}
    bag = write_with_bag_writer(tmp_path / "arm", late_start_messages(trials), WITH_STEPS)
    expected = _controller_scores(tmp_path, "ours", trials)
    code, stdout, stderr = run_metrics([bag, *RAW_OPTIONS, "--out", tmp_path / "raw"], capsys)
    assert code == 0, stderr
    assert "smooth reference (sine or triangle), whole arm" in stdout and "smooth reference (sine or triangle), " \
        "base_joint" in stdout
    written = sorted(path.name for path in (tmp_path / "raw").glob("*.csv"))
    assert written == ["smooth_base_joint.csv", "smooth_shoulder_joint.csv", "smooth_whole_arm.csv"]
    for joint in trials:
        (row,) = read_csv(tmp_path / "raw" / f"smooth_{joint}.csv")
        assert row["controller"] == "arm"
        assert float(row["rms_e_deg"]) == pytest.approx(expected[joint].rms_error_deg, rel=1e-12)
    (arm,) = read_csv(tmp_path / "raw" / "smooth_whole_arm.csv")
    assert float(arm["rms_e_deg"]) == pytest.approx(math.hypot(*(m.rms_error_deg for m in expected.values())),
                                                    rel=1e-12)
    markdown = (tmp_path / "raw" / "metrics.md").read_text()
    for joint in trials:
        assert f"| arm | `{bag}` | {STATE_TOPIC} + {REFERENCE_TOPIC} + {PWM_TOPIC} | smooth | {joint} |" in markdown
    code, _, stderr = run_metrics([bag, "--out", tmp_path / "state"], capsys)
    assert code == 0, stderr
    assert sorted(path.name for path in (tmp_path / "state").glob("*.csv")) == written
    (arm_state,) = read_csv(tmp_path / "state" / "smooth_whole_arm.csv")
    assert float(arm_state["rms_e_deg"]) == pytest.approx(float(arm["rms_e_deg"]), rel=1e-9)
