"""The offline bag reader: bag layouts, chunk compressions, the CDR layout parser it uses, errors.

Bags are written here as real MCAP files (ros2 profile, ros2msg schemas, CDR payloads) with the
mcap and mcap_ros2 writers, from known signals, then read back. test_metrics_cli.py reuses the
writers of this module (`import test_bag_reader`).
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import FIXTURES
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from rbf_controller.bags.reader import (
    BagError,
    NothingReadable,
    bag_files,
    read_controller_state,
    topics,
)
from rbf_controller.bags.mcap_scan import scan_bag
from rbf_controller.wire.multiarray_cdr import parse_cdr_layout

STATE_TOPIC = "/controller_state"
STATE_TYPE = "std_msgs/msg/Float64MultiArray"
# The controller's fields today, in its order; the reader must find them by name.
FIELDS = (
    "stamp", "reference", "reference_velocity", "position", "velocity", "error", "error_rate",
    "combined_error", "disturbance_estimate", "weight_norm", "torque", "pwm",
)
DT = 0.002  # 500 Hz
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


# --------------------------------------------------------------------------------------------
# Schemas and payloads


def _msg_folder() -> Path:
    for prefix in (Path(sys.prefix), Path(__file__).resolve().parents[1] / ".venv"):
        folder = prefix / "share" / "std_msgs" / "msg"
        if (folder / "Float64MultiArray.msg").is_file():
            return folder
    raise FileNotFoundError("std_msgs message definitions (share/std_msgs/msg) not found")


def float64_multiarray_schema() -> str:
    """The ros2msg schema text as rosbag2 writes it: the type, then each dependency after a ===
    line and `MSG: <type>`."""
    folder = _msg_folder()
    separator = "=" * 80
    return "\n".join([
        (folder / "Float64MultiArray.msg").read_text(),
        separator, "MSG: std_msgs/MultiArrayLayout", (folder / "MultiArrayLayout.msg").read_text(),
        separator, "MSG: std_msgs/MultiArrayDimension", (folder / "MultiArrayDimension.msg").read_text(),
    ])


def string_schema() -> str:
    return (_msg_folder() / "String.msg").read_text()


def encode_float64_multiarray(dims, data_offset, data, *, little_endian=True) -> bytes:
    """Plain CDR of a Float64MultiArray, written independently of the reader under test.

    dims: [(label, size, stride)]. Alignment counts from the end of the 4-byte header.
    """
    order = "<" if little_endian else ">"
    out = bytearray(b"\x00\x01\x00\x00" if little_endian else b"\x00\x00\x00\x00")

    def align(size):
        while (len(out) - 4) % size:
            out.append(0)

    def u32(value):
        align(4)
        out.extend(struct.pack(order + "I", value))

    u32(len(dims))
    for label, size, stride in dims:
        raw = label.encode() + b"\0"
        u32(len(raw))
        out.extend(raw)
        u32(size)
        u32(stride)
    u32(data_offset)
    u32(len(data))
    if len(data):
        align(8)
        out.extend(struct.pack(f"{order}{len(data)}d", *data))
    return bytes(out)


def state_dims(joints, fields):
    n, f = len(joints), len(fields)
    return [(",".join(joints), n, n * f), (",".join(fields), f, f)]


def state_message(joints, fields, values) -> dict:
    """A Float64MultiArray as a dict for the mcap_ros2 writer; values (n joints, F fields)."""
    return {
        "layout": {
            "dim": [{"label": label, "size": size, "stride": stride} for label, size, stride in state_dims(joints, fields)],
            "data_offset": 0,
        },
        "data": np.asarray(values, dtype=float).ravel().tolist(),
    }


# --------------------------------------------------------------------------------------------
# Known signals


def smooth_trial(duration=6.0, error_scale=1.0, t0=12.5, shift=0.0) -> dict[str, np.ndarray]:
    """Sine reference tracked with a known error e = q - q_d; every field a distinct signal [SI]."""
    stamp = t0 + DT * np.arange(round(duration / DT))
    tau = stamp - t0
    reference = 0.35 * np.sin(2 * np.pi * tau / 2.0) + shift
    error = error_scale * (0.01 * np.sin(2 * np.pi * 1.5 * tau) + 0.003)
    position = reference - error
    signals = {
        "stamp": stamp,
        "reference": reference,
        "reference_velocity": 0.35 * np.pi * np.cos(2 * np.pi * tau / 2.0),
        "position": position,
        "pwm": np.clip(1.5 * np.sin(2 * np.pi * tau / 2.0 + 0.3), -1.0, 1.0),
    }
    for k, name in enumerate(FIELDS):
        # error is the controller's e = q - q_d; the rest are distinct, recognisable ramps.
        signals.setdefault(name, -error if name == "error" else 1000.0 * k + 0.25 * np.arange(stamp.size) + shift)
    return signals


def square_trial(duration=6.0, amplitude=0.35, zeta=0.5, omega=20.0, t0=3.0) -> dict[str, np.ndarray]:
    """Square reference (0 until 0.5 s, then +A, then alternating ±A every 1 s) followed by the
    underdamped second-order step response of each step, restarted from the previous reference.

    Each 1 s segment settles to e^(-ζω·1 s) ≈ 5e-5 of the step, so the restart is exact to far
    below the 2 % band, and the overshoot is the textbook exp(-ζπ/sqrt(1-ζ²)).
    """
    stamp = t0 + DT * np.arange(round(duration / DT))
    tau = stamp - t0
    level = np.where(tau < 0.5, 0.0, np.where(np.floor(tau - 0.5) % 2 == 0, amplitude, -amplitude))
    position = np.zeros_like(tau)
    change = np.flatnonzero(np.diff(level)) + 1
    damped = omega * np.sqrt(1 - zeta**2)
    for start, end in zip(change, [*change[1:], tau.size]):
        before, after = level[start - 1], level[start]
        s = tau[start:end] - tau[start]
        response = 1 - np.exp(-zeta * omega * s) * (np.cos(damped * s) + zeta / np.sqrt(1 - zeta**2) * np.sin(damped * s))
        position[start:end] = before + (after - before) * response
    signals = smooth_trial(duration=duration, t0=t0)
    signals.update(reference=level, position=position, error=position - level,
                   reference_velocity=np.zeros_like(tau),
                   pwm=np.clip(40.0 * (level - position), -1.0, 1.0))
    return signals


def as_rows(per_joint: list[dict[str, np.ndarray]], fields=FIELDS) -> np.ndarray:
    """(N, n joints, F fields) array of the signals, in the given field order."""
    return np.stack([np.stack([signals[name] for name in fields], axis=-1) for signals in per_joint], axis=1)


# --------------------------------------------------------------------------------------------
# Writing bags


def write_state_mcap(path, rows, *, joints=("shoulder_joint",), fields=FIELDS, compression="zstd",
                     chunk_size=16 * 1024, order=None, little_endian=True, chunked=True,
                     other_topics=True) -> Path:
    """Write one MCAP file with /controller_state messages, one per row of rows (N, n, F).

    The stamp field gives the log time. Little-endian chunked files are written by the
    mcap_ros2 writer (its CDR encoder); big-endian or unchunked ones by the mcap writer with
    payloads from `encode_float64_multiarray`. `order` permutes the write order of the rows.
    other_topics adds /joint_pwm_cmd (same type, empty layout) and /rosout-like strings, so the
    reader must pick its topic out of a mixed chunk.
    """
    path = Path(path)
    rows = np.asarray(rows, dtype=float)
    stamp_index = list(fields).index("stamp")
    sequence = range(rows.shape[0]) if order is None else order
    with open(path, "wb") as stream:
        if little_endian and chunked:
            writer = Ros2Writer(stream, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
            state_schema = writer.register_msgdef(STATE_TYPE, float64_multiarray_schema())
            text_schema = writer.register_msgdef("std_msgs/msg/String", string_schema())
            for k in sequence:
                log_time = int(round(rows[k, 0, stamp_index] * 1e9))
                writer.write_message(STATE_TOPIC, state_schema, state_message(joints, fields, rows[k]), log_time=log_time)
                if other_topics:
                    command = {"layout": {"dim": [], "data_offset": 0}, "data": rows[k, :, -1].tolist()}
                    writer.write_message("/joint_pwm_cmd", state_schema, command, log_time=log_time)
                    if k % 100 == 0:
                        writer.write_message("/notes", text_schema, {"data": f"step {k}"}, log_time=log_time)
            writer.finish()
        else:
            writer = McapWriter(stream, chunk_size=chunk_size, compression=COMPRESSIONS[compression],
                                use_chunking=chunked)
            writer.start(profile="ros2", library="test_bag_reader")
            schema_id = writer.register_schema(STATE_TYPE, "ros2msg", float64_multiarray_schema().encode())
            channel_id = writer.register_channel(STATE_TOPIC, "cdr", schema_id)
            command_id = writer.register_channel("/joint_pwm_cmd", "cdr", schema_id)
            dims = state_dims(joints, fields)
            for k in sequence:
                log_time = int(round(rows[k, 0, stamp_index] * 1e9))
                payload = encode_float64_multiarray(dims, 0, rows[k].ravel().tolist(), little_endian=little_endian)
                writer.add_message(channel_id, log_time, payload, log_time)
                if other_topics:
                    command = encode_float64_multiarray([], 0, rows[k, :, -1].tolist(), little_endian=little_endian)
                    writer.add_message(command_id, log_time, command, log_time)
            writer.finish()
    return path


def write_metadata(folder: Path, files: list[Path], message_count: int) -> None:
    """A rosbag2 metadata.yaml (version 9, as Jazzy writes it) listing `files` in order."""
    info = {
        "version": 9,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": 1},
        "starting_time": {"nanoseconds_since_epoch": 0},
        "message_count": message_count,
        "topics_with_message_count": [{
            "topic_metadata": {"name": STATE_TOPIC, "type": STATE_TYPE, "serialization_format": "cdr",
                               "offered_qos_profiles": "", "type_description_hash": ""},
            "message_count": message_count,
        }],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file.name for file in files],
        "files": [{"path": file.name} for file in files],
        "custom_data": {},
        "ros_distro": "jazzy",
    }
    (folder / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))


BAG_LAYOUTS = ("folder_with_metadata", "split_with_metadata", "split_without_metadata", "single_file")


def write_bag(where: Path, name: str, rows, *, layout="folder_with_metadata", compression="zstd", **options) -> Path:
    """Write the rows as a bag in one of BAG_LAYOUTS under `where`; return the path a user would
    give (the folder, or the .mcap file for single_file)."""
    rows = np.asarray(rows, dtype=float)
    if layout == "single_file":
        return write_state_mcap(where / f"{name}.mcap", rows, compression=compression, **options)
    folder = where / name
    folder.mkdir(parents=True)
    parts = 1 if layout == "folder_with_metadata" else 3
    files = []
    for index, part in enumerate(np.array_split(np.arange(rows.shape[0]), parts)):
        files.append(write_state_mcap(folder / f"{name}_{index}.mcap", rows[part], compression=compression, **options))
    if layout != "split_without_metadata":
        write_metadata(folder, files, rows.shape[0])
    return folder


def fields_of(rows, joint_index=0, fields=FIELDS) -> dict[str, np.ndarray]:
    return {name: rows[:, joint_index, k] for k, name in enumerate(fields)}


def write_payloads_mcap(path, payloads, *, topic=STATE_TOPIC) -> Path:
    """One unchunked MCAP file with each payload, as is, a message of `topic` (log time = index)."""
    path = Path(path)
    with open(path, "wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(STATE_TYPE, "ros2msg", float64_multiarray_schema().encode())
        channel = writer.register_channel(topic, "cdr", schema)
        for k, payload in enumerate(payloads):
            writer.add_message(channel, k, payload, k)
        writer.finish()
    return path


# --------------------------------------------------------------------------------------------
# The decoder against mcap_ros2's


def decode_with_wire_parser(payload: bytes):
    """(dims, data_offset, data (count,) float64) of one payload, by `wire.multiarray_cdr`'s
    layout parser, which the reader uses for every layout it meets."""
    layout = parse_cdr_layout(payload, 0, len(payload))
    data = np.frombuffer(payload, dtype=layout.float_dtype, count=layout.count, offset=layout.data_start)
    return layout.dims, layout.data_offset, data.astype(np.float64)


def test_test_encoder_writes_the_same_bytes_as_mcap_ros2():
    encode = serialize_dynamic(STATE_TYPE, float64_multiarray_schema())[STATE_TYPE]
    joints, values = ("a", "bb"), np.arange(24.0).reshape(2, 12) / 7
    ours = encode_float64_multiarray(state_dims(joints, FIELDS), 0, values.ravel().tolist())
    assert ours == encode(state_message(joints, FIELDS, values))


def test_decoder_agrees_with_mcap_ros2_on_every_message_of_a_bag(tmp_path):
    joints = ("base_joint", "shoulder_joint", "x")
    rows = as_rows([smooth_trial(1.0, shift=0.1 * j) for j in range(len(joints))])
    path = write_state_mcap(tmp_path / "b.mcap", rows, joints=joints)
    checked = 0
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, reference in reader.iter_decoded_messages():
            if channel.topic == "/notes":
                continue
            dims, data_offset, data = decode_with_wire_parser(message.data)
            assert [(d.label, d.size, d.stride) for d in dims] == [
                (d.label, d.size, d.stride) for d in reference.layout.dim]
            assert data_offset == reference.layout.data_offset
            np.testing.assert_array_equal(data, np.asarray(reference.data, dtype=float))
            checked += 1
    assert checked == 2 * rows.shape[0]  # the state and the empty-layout command messages


@pytest.mark.parametrize("little_endian", [True, False], ids=["little_endian", "big_endian"])
def test_both_byte_orders_decode_like_mcap_ros2(little_endian):
    decode = DecoderFactory().decoder_for("cdr", _schema_record())
    dims = [("j1,j2", 2, 6), ("stamp,x,y", 3, 3), ("", 0, 0)]
    data = [0.5, -1.25, 3e300, -0.0, 1e-310, np.pi]
    payload = encode_float64_multiarray(dims, 0, data, little_endian=little_endian)
    assert payload[:2] == (b"\x00\x01" if little_endian else b"\x00\x00")
    reference = decode(payload)
    ours, _, values = decode_with_wire_parser(payload)
    assert [(d.label, d.size, d.stride) for d in ours] == dims == [
        (d.label, d.size, d.stride) for d in reference.layout.dim]
    np.testing.assert_array_equal(values, np.asarray(reference.data))
    np.testing.assert_array_equal(values, data)
    assert values.dtype == np.float64 and values.dtype.isnative


def _schema_record():
    from mcap.records import Schema

    return Schema(id=1, name=STATE_TYPE, encoding="ros2msg", data=float64_multiarray_schema().encode())


def test_a_big_endian_bag_reads_the_same_values(tmp_path):
    rows = as_rows([smooth_trial(2.0)])
    little = read_controller_state(write_state_mcap(tmp_path / "le.mcap", rows, little_endian=True))
    big = read_controller_state(write_state_mcap(tmp_path / "be.mcap", rows, little_endian=False))
    for name in FIELDS:
        np.testing.assert_array_equal(big[name], little[name])
        np.testing.assert_array_equal(big[name], rows[:, 0, FIELDS.index(name)])


def test_malformed_payloads_are_refused_in_one_line(tmp_path):
    good = encode_float64_multiarray([("a", 1, 1)], 0, [1.0, 2.0])
    for k, payload in enumerate((b"\x00", b"\x00\x07\x00\x00" + good[4:], good[:-4], good[:10])):
        with pytest.raises(BagError) as caught:
            read_controller_state(write_payloads_mcap(tmp_path / f"malformed_{k}.mcap", [payload]))
        assert "\n" not in str(caught.value)


# --------------------------------------------------------------------------------------------
# Bag layouts and compressions


@pytest.mark.parametrize("compression", sorted(COMPRESSIONS))
@pytest.mark.parametrize("layout", BAG_LAYOUTS)
def test_decoded_arrays_equal_what_was_written(tmp_path, layout, compression):
    rows = as_rows([smooth_trial(4.0)])
    bag = write_bag(tmp_path, "trial", rows, layout=layout, compression=compression)
    series = read_controller_state(bag)
    assert series.fields == FIELDS and series.origin.available_fields == FIELDS
    assert series.joint == "shoulder_joint" and series.origin.joints == ("shoulder_joint",)
    assert len(series) == rows.shape[0]
    for name, written in fields_of(rows).items():
        np.testing.assert_array_equal(series[name], written, err_msg=name)
    assert len(series.origin.files) == (3 if layout.startswith("split") else 1)
    assert series.origin.truncated_files == ()
    assert topics(bag) == {STATE_TOPIC: STATE_TYPE, "/joint_pwm_cmd": STATE_TYPE, "/notes": "std_msgs/msg/String"}


def test_split_files_without_metadata_are_read_in_numeric_order(tmp_path):
    for index in (10, 2, 0, 1, 11):
        (tmp_path / f"run_{index}.mcap").write_bytes(b"")
    assert [f.name for f in bag_files(tmp_path)] == [f"run_{k}.mcap" for k in (0, 1, 2, 10, 11)]


def test_metadata_order_is_used_and_a_metadata_path_means_its_folder(tmp_path):
    rows = as_rows([smooth_trial(1.0)])
    files = [write_state_mcap(tmp_path / name, rows[part]) for name, part in
             [("b_1.mcap", slice(250, 500)), ("b_0.mcap", slice(0, 250))]]
    write_metadata(tmp_path, files, rows.shape[0])
    assert bag_files(tmp_path) == files  # the metadata's order, not the names'
    assert bag_files(tmp_path / "metadata.yaml") == files
    # read in that order, the stamps go back where b_0 begins: not one run, refused
    message = _one_line_bag_error(tmp_path / "metadata.yaml")
    assert "stamps go back 1 time(s) in the order recorded, first at sample 251" in message


def test_unchunked_file_is_read(tmp_path):
    rows = as_rows([smooth_trial(1.0)])
    series = read_controller_state(write_state_mcap(tmp_path / "flat.mcap", rows, chunked=False))
    np.testing.assert_array_equal(series["position"], rows[:, 0, FIELDS.index("position")])


def test_stamps_that_go_back_in_recording_order_are_refused(tmp_path):
    # The controller never steps at a stamp at or before its previous one (SampleClock), so a
    # topic whose stamps go back is not one run: a restarted clock, or two controllers on one
    # topic. Sorting by stamp would interleave them and score the mixture.
    rows = as_rows([smooth_trial(1.0)])
    order = np.r_[np.arange(300, 500), np.arange(0, 300)]  # the second half recorded first
    message = _one_line_bag_error(write_state_mcap(tmp_path / "restarted.mcap", rows, order=order))
    assert "restarted.mcap" in message and STATE_TOPIC in message
    assert "stamps go back 1 time(s) in the order recorded" in message
    assert f"first at sample 201: {rows[0, 0, 0]:.6f} s after {rows[499, 0, 0]:.6f} s" in message
    shuffled = np.random.default_rng(3).permutation(rows.shape[0])
    message = _one_line_bag_error(write_state_mcap(tmp_path / "shuffled.mcap", rows, order=shuffled))
    decreases = int((np.diff(rows[shuffled, 0, 0]) < 0).sum())
    assert f"stamps go back {decreases} time(s)" in message


# --------------------------------------------------------------------------------------------
# Layout: joints and fields by name


def test_fields_are_found_by_name_whatever_their_order_or_number(tmp_path):
    signals = smooth_trial(1.0)
    signals["friction_estimate"] = np.linspace(-1.0, 1.0, signals["stamp"].size)
    fields = ("torque", "friction_estimate", *[name for name in FIELDS if name != "torque"])
    rows = as_rows([signals], fields)
    series = read_controller_state(write_state_mcap(tmp_path / "more.mcap", rows, fields=fields))
    assert series.origin.available_fields == fields
    for name in fields:
        np.testing.assert_array_equal(series[name], signals[name], err_msg=name)


def test_joints_are_picked_by_name(tmp_path):
    joints = ("base_joint", "shoulder_joint")
    trials = [smooth_trial(1.0, error_scale=1.0), smooth_trial(1.0, error_scale=3.0, shift=0.2)]
    path = write_state_mcap(tmp_path / "two.mcap", as_rows(trials), joints=joints)
    assert read_controller_state(path).joint == "base_joint"  # default: the first joint
    shoulder = read_controller_state(path, joint="shoulder_joint")
    assert shoulder.origin.joints == joints
    for name in FIELDS:
        np.testing.assert_array_equal(shoulder[name], trials[1][name], err_msg=name)
    with pytest.raises(BagError, match=r"no joint 'elbow_joint'.*base_joint, shoulder_joint") as caught:
        read_controller_state(path, joint="elbow_joint")
    assert "\n" not in str(caught.value)


def test_only_the_requested_fields_are_kept(tmp_path):
    rows = as_rows([smooth_trial(1.0)])
    series = read_controller_state(write_state_mcap(tmp_path / "b.mcap", rows), fields=["pwm", "position"])
    assert series.fields == ("stamp", "pwm", "position")
    np.testing.assert_array_equal(series["pwm"], rows[:, 0, FIELDS.index("pwm")])
    with pytest.raises(KeyError, match="torque"):
        series["torque"]
    assert not series.stamp.flags.writeable
    with pytest.raises(BagError, match=r"no field\(s\) gain.*its fields: stamp, reference"):
        read_controller_state(tmp_path / "b.mcap", fields=["gain"])


def test_a_layout_change_inside_a_bag_is_decoded_on_both_sides(tmp_path):
    # e.g. two layouts taking turns (a publisher that adds a field to every other message),
    # so that every chunk holds both; the stamps increase throughout
    first, second = smooth_trial(1.0), smooth_trial(1.0, t0=12.5 + DT / 2, shift=0.5)
    second["friction_estimate"] = np.full(second["stamp"].size, 7.0)
    fields_after = (*FIELDS[:3], "friction_estimate", *FIELDS[3:])
    with open(tmp_path / "mixed.mcap", "wb") as stream:
        writer = Ros2Writer(stream, chunk_size=4096)
        schema = writer.register_msgdef(STATE_TYPE, float64_multiarray_schema())
        # Interleaved, so that every chunk holds both layouts.
        parts = [(signals, fields, as_rows([signals], fields)) for signals, fields in
                 ((first, FIELDS), (second, fields_after))]
        for k in range(first["stamp"].size):
            for signals, fields, rows in parts:
                writer.write_message(STATE_TOPIC, schema, state_message(["j"], fields, rows[k]),
                                     log_time=int(signals["stamp"][k] * 1e9))
        writer.finish()
    series = read_controller_state(tmp_path / "mixed.mcap", fields=["position", "pwm"])
    for name in ("stamp", "position", "pwm"):
        np.testing.assert_array_equal(series[name], np.column_stack([first[name], second[name]]).ravel())


def test_data_offset_and_strides_follow_the_multiarray_layout(tmp_path):
    # data[data_offset + dim[1].stride * i + j], here with 2 padding elements in front and a
    # stride of F + 1 (one spare element per joint)
    joints, fields = ("a", "b"), ("stamp", "position")
    stamps = np.arange(5) * DT
    dims = [("a,b", 2, 6), ("stamp,position", 2, 3)]
    with open(tmp_path / "padded.mcap", "wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(STATE_TYPE, "ros2msg", float64_multiarray_schema().encode())
        channel = writer.register_channel(STATE_TOPIC, "cdr", schema)
        for k, stamp in enumerate(stamps):
            data = [-1.0, -1.0, stamp, 10.0 + k, -1.0, stamp, 20.0 + k, -1.0]
            writer.add_message(channel, k, encode_float64_multiarray(dims, 2, data), k)
        writer.finish()
    series = read_controller_state(tmp_path / "padded.mcap", joint="b")
    assert series.origin.joints == joints and series.origin.available_fields == fields
    np.testing.assert_array_equal(series["position"], 20.0 + np.arange(5))
    np.testing.assert_array_equal(series.stamp, stamps)


def test_batched_messages_give_every_step_in_order(tmp_path):
    # A controller with state_batch 4: full batches under an outer "sample" dimension, then what
    # it flushes when steps pause: a partial batch of 3 and a single step (2-D layout).
    joints = ("a", "b")
    signals = [smooth_trial(0.1), smooth_trial(0.1, shift=0.3)]  # 50 steps, 2 joints
    rows = as_rows(signals)  # (50, 2, F)
    n, f = rows.shape[1], rows.shape[2]
    batches = [(k, 4) for k in range(0, 44, 4)] + [(44, 3), (47, 1), (48, 2)]
    with open(tmp_path / "batched.mcap", "wb") as stream:
        writer = McapWriter(stream, chunk_size=1024)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(STATE_TYPE, "ros2msg", float64_multiarray_schema().encode())
        channel = writer.register_channel(STATE_TOPIC, "cdr", schema)
        for first, size in batches:
            dims = state_dims(joints, FIELDS)
            if size > 1:
                dims = [("sample", size, size * n * f), *dims]
            payload = encode_float64_multiarray(dims, 0, rows[first:first + size].ravel().tolist())
            log_time = int(rows[first, 0, 0] * 1e9)
            writer.add_message(channel, log_time, payload, log_time)
        writer.finish()
    for joint, expected in zip(joints, signals):
        series = read_controller_state(tmp_path / "batched.mcap", joint=joint)
        assert len(series) == 50
        for name in FIELDS:
            np.testing.assert_array_equal(series[name], expected[name])


def test_a_batch_larger_than_readers_accept_is_refused(tmp_path):
    dims = [("sample", 1001, 1001 * len(FIELDS)), *state_dims(("j",), FIELDS)]
    with open(tmp_path / "huge.mcap", "wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(STATE_TYPE, "ros2msg", float64_multiarray_schema().encode())
        channel = writer.register_channel(STATE_TOPIC, "cdr", schema)
        writer.add_message(channel, 0, encode_float64_multiarray(dims, 0, [0.0] * (1001 * len(FIELDS))), 0)
        writer.finish()
    with pytest.raises(BagError, match="1001 samples per message; readable: 1 to 1000"):
        read_controller_state(tmp_path / "huge.mcap")


# --------------------------------------------------------------------------------------------
# Files that end early, and errors


def test_a_file_cut_short_is_read_up_to_the_cut(tmp_path):
    # what a recorder killed mid-write leaves: no summary, no footer, a partial last chunk
    rows = as_rows([smooth_trial(4.0)])
    whole = write_state_mcap(tmp_path / "whole.mcap", rows).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    series = read_controller_state(cut)
    assert series.origin.truncated_files == (cut,)
    lost, size = series.origin.lost_bytes[cut]
    assert size == len(whole) * 2 // 3 and 0 < lost < size  # the incomplete last record
    assert 0 < len(series) < rows.shape[0]
    for name, written in fields_of(rows).items():
        np.testing.assert_array_equal(series[name], written[: len(series)])
    assert topics(cut) == {STATE_TOPIC: STATE_TYPE, "/joint_pwm_cmd": STATE_TYPE, "/notes": "std_msgs/msg/String"}


def test_a_file_cut_before_its_first_message_is_nothing_readable(tmp_path):
    whole = write_state_mcap(tmp_path / "whole.mcap", as_rows([smooth_trial(4.0)])).read_bytes()
    cut = tmp_path / "crashed_at_start.mcap"
    cut.write_bytes(whole[:200])  # magic, header, a schema or two: no complete chunk
    with pytest.raises(NothingReadable, match="nothing readable"):
        read_controller_state(cut)


def _one_line_bag_error(path, **options) -> str:
    with pytest.raises(BagError) as caught:
        read_controller_state(path, **options)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_a_missing_path_is_named(tmp_path):
    message = _one_line_bag_error(tmp_path / "nowhere")
    assert "nowhere" in message and "no such file or folder" in message


def test_a_file_that_is_not_mcap_is_named(tmp_path):
    (tmp_path / "notes.mcap").write_text("a text file\n")
    assert "not an MCAP file" in _one_line_bag_error(tmp_path / "notes.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert "not an MCAP file (it is empty)" in _one_line_bag_error(tmp_path / "empty.mcap")
    (tmp_path / "folder").mkdir()
    assert "no .mcap files" in _one_line_bag_error(tmp_path / "folder")


def test_an_empty_bag_says_so(tmp_path):
    folder = tmp_path / "empty_bag"
    folder.mkdir()
    with open(folder / "empty_bag_0.mcap", "wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(STATE_TYPE, "ros2msg", float64_multiarray_schema().encode())
        writer.register_channel(STATE_TOPIC, "cdr", schema)
        writer.finish()
    write_metadata(folder, [folder / "empty_bag_0.mcap"], 0)
    assert "empty bag: no messages" in _one_line_bag_error(folder)
    assert topics(folder) == {STATE_TOPIC: STATE_TYPE}


def test_a_missing_topic_is_named_with_the_topics_the_bag_has(tmp_path):
    rows = as_rows([smooth_trial(0.2)])
    path = write_state_mcap(tmp_path / "b.mcap", rows)
    message = _one_line_bag_error(path, topic="/qarm/controller_state")
    assert "/qarm/controller_state" in message
    assert "/controller_state (std_msgs/msg/Float64MultiArray)" in message and "/notes" in message
    assert "did you mean --topic /controller_state" in message


def test_a_topic_of_another_type_is_refused(tmp_path):
    path = write_state_mcap(tmp_path / "b.mcap", as_rows([smooth_trial(0.2)]))
    message = _one_line_bag_error(path, topic="/notes")
    assert "std_msgs/msg/String" in message and STATE_TYPE in message


def _chunk_offsets(data: bytes) -> list[int]:
    """Where each chunk record of an MCAP file starts [bytes] (its opcode byte)."""
    position, found = 8, []
    while position + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, position)
        if opcode == 0x06:
            found.append(position)
        elif opcode == 0x0F:  # data end
            break
        position += 9 + length
    return found


def _flip_a_position_bit(data: bytearray, chunk: int, positions: np.ndarray) -> None:
    """Flip the lowest mantissa bit of a stored position inside the uncompressed chunk at byte
    `chunk`: a scored value changed, the records still parse."""
    end = chunk + 9 + struct.unpack_from("<Q", data, chunk + 1)[0]
    at = next(found for found in (data.find(struct.pack("<d", v), chunk, end) for v in positions if v) if found > 0)
    data[at] ^= 0x01


@pytest.mark.parametrize("crc", ["stored", "zero"])
def test_a_chunk_that_fails_its_crc_is_refused_naming_the_file_and_chunk(tmp_path, crc):
    rows = as_rows([smooth_trial(1.0)])
    path = write_state_mcap(tmp_path / "b.mcap", rows, compression="none")
    data = bytearray(path.read_bytes())
    chunk = _chunk_offsets(bytes(data))[1]
    stored_crc = struct.unpack_from("<I", data, chunk + 9 + 24)[0]
    assert stored_crc  # the mcap writer computes chunk CRCs, as rosbag2's writer does
    if crc == "zero":  # 0 means "not computed" (MCAP spec): nothing to check
        struct.pack_into("<I", data, chunk + 9 + 24, 0)
    position = fields_of(rows)["position"]
    _flip_a_position_bit(data, chunk, position)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    if crc == "zero":
        series = read_controller_state(damaged)  # read; the flipped value is what it holds
        assert np.count_nonzero(series["position"] != position) == 1
        return
    message = _one_line_bag_error(damaged)
    assert str(damaged) in message and f"record at byte {chunk}" in message and "CRC" in message


@pytest.mark.parametrize("name", ["talker", "wbag", "multiple_files", "cdr_test"])
def test_every_chunk_of_the_real_rosbag2_bags_passes_its_crc(name):
    # rosbag2's zstd chunks carry a CRC, cdr_test's uncompressed chunk 0 (not computed): all read
    bag = FIXTURES / name
    found = topics(bag)
    received = dict.fromkeys(found, 0)

    def sink(topic):
        def count(buffer, starts, sizes, log_times, file):
            received[topic] += starts.size
        return count

    scan = scan_bag(bag, {topic: sink(topic) for topic in found}, found)
    assert scan.wanted_counts == received and sum(received.values()) > 0


@pytest.mark.parametrize("name", ["talker", "wbag", "multiple_files", "cdr_test"])
def test_real_rosbag2_bags_list_their_topics_and_lack_the_state_topic(name):
    bag = FIXTURES / name
    metadata = bag / "metadata.yaml"
    if metadata.is_file():
        info = yaml.safe_load(metadata.read_text())["rosbag2_bagfile_information"]
        expected = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in info["topics_with_message_count"]}
    else:
        expected = {"/chatter": "std_msgs/msg/String"}  # multiple_files: what its channels say
    assert topics(bag) == expected
    message = _one_line_bag_error(bag)
    assert f"no topic {STATE_TOPIC}" in message
    assert all(topic in message for topic in expected)
    assert len(bag_files(bag)) == {"talker": 1, "wbag": 5, "multiple_files": 3, "cdr_test": 1}[name]
