"""Read a trial from an MCAP bag, offline and without ROS (no rclpy), as a `core.trace.Trace`.

- `read_controller_state`: what the controller published on `/controller_state`
  (std_msgs/msg/Float64MultiArray, the layout of `core.state_layout`): one control step per
  message, or B steps per message under an outer `sample` dimension; fields are looked up by
  name, never by position, so fields can be added later.
- `read_raw_trial`: the same trial rebuilt from a robot's own topics (sensor_msgs/JointState,
  trajectory_msgs/JointTrajectory, std_msgs/Float64MultiArray commands), as the controller saw it.

Both return a Trace whose `origin` is a `BagOrigin`: the files read, the files a killed recorder
left unclosed, and what was left out or assumed. Errors are `BagError` with a one-line message
that names the bag, so a command can print it as is.

Where the parts are: `layout` finds a bag's files (folder, metadata.yaml, split files);
`mcap_scan` walks their records and hands each wanted topic's payloads over a chunk at a time
(why by hand, and the reading speed: its docstring); `compression` decompresses chunks and
payloads within bounds; the collectors here decode the payloads. Whatever a file holds,
reading ends with valid results or a BagError, in time about linear in the bytes read and
memory bounded by the caps of those modules; test_bag_fuzz.py holds the reader to that.

The payloads are decoded with the wire decoders, a whole batch at a time, for the speed the
scan allows: the controller's messages all share one layout (same labels, same sizes), so
their serialized prefix is byte-identical; each batch is checked against the layout parsed by
`wire.multiarray_cdr` from its first message and the wanted float64 columns are gathered from
all of its messages at once with numpy. Messages with another layout are parsed on their own.
Only the requested fields of the requested joint are kept, so memory grows with
N·(fields kept), not with the size of the messages. JointStates are decoded the same way
(`wire.joint_state_cdr.JointStateDecoder` for the first message of each layout, numpy gathers
for the rest), the few references with `wire.trajectory_cdr.decode_trajectory` (mcap_ros2 turns
the 31,000 points of a 62 s reference into Python objects in 0.35 s, longer than reading the
rest of the bag), and sampled with the controller's own `core.inputs.SampledTrajectory`. A
62 s, 500 Hz three-topic raw bag (62,001 messages) reads in 0.13 s, about 460,000 messages/s
(0.18 s with zstd per message).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from rbf_controller.bags.compression import not_cdr_hint
from rbf_controller.bags.errors import BagError, MissingTopic, NothingReadable, printable
from rbf_controller.bags.layout import bag_files, load_metadata
from rbf_controller.bags.mcap_scan import LOSS_BOUND_METADATA, BagScan, BatchSink, UnclosedFile, scan_bag, topics
from rbf_controller.core import metrics
from rbf_controller.core.inputs import InputRejected, JointSelector, SampledTrajectory, trajectory_from_points
from rbf_controller.core.state_layout import MAX_SAMPLES_PER_MESSAGE, SAMPLE_DIMENSION, STAMP_FIELD
from rbf_controller.core.trace import Trace
from rbf_controller.wire.joint_state_cdr import JointStateDecoder, MalformedJointState
from rbf_controller.wire.multiarray_cdr import CdrLayout, MalformedMultiArray, parse_cdr_layout
from rbf_controller.wire.trajectory_cdr import DecodedTrajectory, MalformedTrajectory
from rbf_controller.wire.trajectory_cdr import decode_trajectory as decode_joint_trajectory

CONTROLLER_STATE_TOPIC = "/controller_state"
CONTROLLER_STATE_TYPE = "std_msgs/msg/Float64MultiArray"  # also the type of the PWM commands
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"
RAW_FIELDS = ("stamp", "reference", "reference_velocity", "position", "velocity", "error", "pwm")


@dataclass(frozen=True, eq=False)
class BagOrigin:
    """Where a bag trace came from and what the reader found on the way (`Trace.origin`).

    source            the bag as given
    topic             the topic read, e.g. "/controller_state" (raw trial: the JointState topic)
    joints            every joint in the messages, in the controller's order
    available_fields  every field name in the messages' layout (first layout seen); raw trial:
                      the fields rebuilt
    files             the MCAP files read, in order
    unclosed_files    {file: UnclosedFile} of the files that were not closed (no data-end
                      record: the recorder was killed) and were read up to their last complete
                      record, with what was read and the loss bound
    raw_topics        the topics a raw trial was rebuilt from; None for the controller state
    stamp_origin_ns   raw trial: the JointState stamp [ns] of its first sample, stamp = 0 s
    notes             raw trial: one line per thing left out or assumed (dropped states,
                      refused references), for the user to see
    """

    source: Path
    topic: str
    joints: tuple[str, ...]
    available_fields: tuple[str, ...]
    files: tuple[Path, ...]
    unclosed_files: Mapping[Path, UnclosedFile] = field(default_factory=lambda: MappingProxyType({}))
    raw_topics: RawTopics | None = None
    stamp_origin_ns: int | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "unclosed_files", MappingProxyType(dict(self.unclosed_files)))

    @property
    def truncated_files(self) -> tuple[Path, ...]:
        """The files not closed by their writer, read up to their last complete record."""
        return tuple(self.unclosed_files)

    @property
    def lost_bytes(self) -> dict[Path, tuple[int, int]]:
        """Per file not closed: (bytes of a partial record after its last complete one, file
        size) [bytes]; what the writer had not yet written is in no file."""
        return {path: (file.partial_bytes, file.size) for path, file in self.unclosed_files.items()}


def _layout_groups(buffer: bytes, starts: np.ndarray, sizes: np.ndarray, where: str
                   ) -> Iterator[tuple[CdrLayout, np.ndarray]]:
    """The Float64MultiArray payloads buffer[starts[m]:starts[m] + sizes[m]], m < M, grouped by
    layout: yields (layout, indices m of the payloads that have it), in order of first message.

    The layout is parsed from the first payload of each group only: the same size and a
    byte-identical prefix (header, dimensions, count, padding) mean the same layout, so the same
    element positions. Raises BagError (`where`: the bag and topic) on a payload that is not one.
    """
    raw = np.frombuffer(buffer, dtype=np.uint8)
    pending = np.ones(starts.size, dtype=bool)
    while True:
        waiting = np.flatnonzero(pending)
        if waiting.size == 0:
            return
        start, size = int(starts[waiting[0]]), int(sizes[waiting[0]])
        try:
            layout = parse_cdr_layout(buffer, start, size)
        except MalformedMultiArray as error:
            raise BagError(f"{where}: {error}{not_cdr_hint(buffer[start : start + 2])}") from None
        candidates = waiting[sizes[waiting] == layout.payload_size]
        prefix = np.frombuffer(layout.prefix, dtype=np.uint8)
        matching = candidates[(raw[starts[candidates, None] + np.arange(prefix.size)] == prefix).all(axis=1)]
        pending[matching] = False
        yield layout, matching


def _gather_floats(buffer: bytes, starts: np.ndarray, byte_offsets: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """(M, K) float64: the 8-byte float of `dtype` at byte_offsets[k] after each starts[m]."""
    raw = np.frombuffer(buffer, dtype=np.uint8)
    lanes = raw[starts[:, None, None] + byte_offsets[None, :, None] + np.arange(8)]
    return lanes.view(dtype).reshape(starts.size, byte_offsets.size).astype(np.float64)


@dataclass(frozen=True)
class _StateColumns:
    """How to pull the kept fields of one joint out of messages with one CDR layout."""

    byte_offsets: np.ndarray  # (B·K,) offset of each kept field of each sample from the payload start [bytes]
    samples: int  # B, control steps per message


def _names(label: str) -> list[str]:
    return [name.strip() for name in label.split(",")]


class _StateCollector:
    """Receives payload batches and keeps the wanted joint's fields as float64 blocks."""

    def __init__(self, source: Path, topic: str, joint: str | None, fields: Sequence[str] | None) -> None:
        self.source = source
        self.topic = topic
        self.joint = joint
        self.fields = None if fields is None else list(dict.fromkeys([STAMP_FIELD, *fields]))
        self.joints: tuple[str, ...] = ()
        self.available_fields: tuple[str, ...] = ()
        self.columns_by_layout: dict[tuple[bytes, int], _StateColumns] = {}
        self.blocks: list[np.ndarray] = []  # (M, K) float64 per decoded group
        self.sequences: list[np.ndarray] = []  # (M,) arrival order, to break stamp ties stably
        self.received = 0

    def _columns_for(self, layout: CdrLayout, file: Path) -> _StateColumns:
        key = (layout.prefix, layout.payload_size)
        columns = self.columns_by_layout.get(key)
        if columns is not None:
            return columns
        where = f"{self.source}: {self.topic} in {file.name}"
        dims = layout.dims
        sample_dim = dims[0] if len(dims) == 3 and dims[0].label == SAMPLE_DIMENSION else None
        if sample_dim is not None:
            dims = dims[1:]
        if len(dims) != 2:
            raise BagError(
                f"{where}: layout has {len(layout.dims)} dimension(s); the controller state has "
                f"2 (dim[0] joints, dim[1] fields), or 3 with an outer '{SAMPLE_DIMENSION}' dimension"
            )
        joint_dim, field_dim = dims
        joints, names = _names(joint_dim.label), _names(field_dim.label)
        if len(joints) != joint_dim.size or len(names) != field_dim.size:
            raise BagError(
                f"{where}: layout labels name {len(joints)} joint(s) and {len(names)} field(s) but "
                f"the sizes say {joint_dim.size} and {field_dim.size}"
            )
        if not self.joints:
            self.joints, self.available_fields = tuple(joints), tuple(names)
            if self.joint is None:
                self.joint = joints[0]
            if self.fields is None:
                self.fields = list(dict.fromkeys([STAMP_FIELD, *names]))
        if self.joint not in joints:
            raise BagError(f"{self.source}: no joint {self.joint!r} in {self.topic}; its joints: {', '.join(joints)}")
        missing = [name for name in self.fields if name not in names]
        if missing:
            raise BagError(
                f"{where}: no field(s) {', '.join(missing)} in the layout; its fields: {', '.join(names)}"
            )
        joint_index = joints.index(self.joint)
        in_sample = np.array(
            [layout.data_offset + field_dim.stride * joint_index + names.index(name) for name in self.fields],
            dtype=np.int64,
        )
        samples = 1 if sample_dim is None else sample_dim.size
        if not 1 <= samples <= MAX_SAMPLES_PER_MESSAGE:
            raise BagError(f"{where}: layout holds {samples} samples per message; "
                           f"readable: 1 to {MAX_SAMPLES_PER_MESSAGE}")
        sample_stride = joint_dim.stride  # MultiArrayLayout: index k of dim d steps by dim[d + 1].stride
        indices = (sample_stride * np.arange(samples, dtype=np.int64)[:, None] + in_sample).ravel()
        if indices.max() >= layout.count:
            raise BagError(
                f"{where}: layout points at element {int(indices.max())} but the message has {layout.count}"
            )
        columns = _StateColumns(layout.data_start + 8 * indices, samples)
        self.columns_by_layout[key] = columns
        return columns

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
        """Decode the messages buffer[starts[m]:starts[m] + sizes[m]], m < M, of one chunk."""
        for layout, matching in _layout_groups(buffer, starts, sizes, f"{self.source}: {self.topic} in {file.name}"):
            columns = self._columns_for(layout, file)
            samples = columns.samples
            values = _gather_floats(buffer, starts[matching], columns.byte_offsets, layout.float_dtype)
            self.blocks.append(values.reshape(matching.size * samples, len(self.fields)))
            # arrival order, then order within the message
            self.sequences.append(((self.received + matching)[:, None] * MAX_SAMPLES_PER_MESSAGE
                                   + np.arange(samples)).ravel())
        self.received += starts.size

    def trace(self, files: Sequence[Path], unclosed: Mapping[Path, UnclosedFile]) -> Trace:
        assert self.fields is not None and self.joint is not None
        values = np.concatenate(self.blocks) if len(self.blocks) > 1 else self.blocks[0]
        sequence = np.concatenate(self.sequences)
        if not np.all(np.diff(sequence) > 0):  # layouts interleaved in a chunk: back to recording order
            values = values[np.argsort(sequence, kind="stable")]
        refuse_stamps_going_back(values[:, 0], 1.0, f"{self.source}: {self.topic}", "sample")
        arrays = {}
        for k, name in enumerate(self.fields):
            column = np.ascontiguousarray(values[:, k])
            column.setflags(write=False)
            arrays[name] = column
        origin = BagOrigin(source=self.source, topic=self.topic, joints=self.joints,
                           available_fields=self.available_fields, files=tuple(files), unclosed_files=unclosed)
        return Trace(arrays, joint=self.joint, origin=origin)


def refuse_stamps_going_back(stamps: np.ndarray, seconds_per_unit: float, where: str, what: str) -> None:
    """Raise BagError if the stamps (N,), in the order recorded, ever decrease.

    The controller never steps at a stamp before its previous one (`core.inputs.SampleClock`
    refuses it and restarts its time base), so stamps that go back are not one run: a restarted
    clock, or two publishers on one topic. Sorting them would interleave the two and score the
    mixture: refused, with how often and where first (`what` k, counted from 1).
    seconds_per_unit: 1 for stamps in s, 1e-9 in ns; where: the bag and topic.
    """
    back = np.flatnonzero(np.diff(stamps) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise BagError(f"{where}: stamps go back {back.size} time(s) in the order recorded, first at {what} "
                       f"{k + 1}: {stamps[k] * seconds_per_unit:.6f} s after {stamps[k - 1] * seconds_per_unit:.6f} s; "
                       "not one run of a clock (restarted, or two publishers on the topic?), so not scored")


def _absolute_topic(topic: str) -> str:
    # Topic names in a bag are fully qualified; accept "controller_state" for "/controller_state".
    return topic if topic.startswith("/") else "/" + topic


def read_controller_state(
    path: str | Path,
    topic: str = CONTROLLER_STATE_TOPIC,
    joint: str | None = None,
    fields: Iterable[str] | None = None,
) -> Trace:
    """Read the controller state of one joint from the bag at `path`.

    path    a bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml
    topic   the controller-state topic (std_msgs/msg/Float64MultiArray), default /controller_state
    joint   the joint to keep, by name; default the first joint of the layout (the only one for
            a single-joint controller)
    fields  the field names to keep (stamp is always kept); default every field of the layout

    Returns a Trace with one (N,) float64 array per kept field, in the order recorded (stamps
    non-decreasing), `joint` set, label "" (the caller labels it) and a BagOrigin as `origin`
    (files read, truncation).

    Raises BagError: the path does not exist, a file is not MCAP or is damaged, the bag holds no
    messages, the topic is missing (the message lists the bag's topics) or has another type, the
    joint or a field is not in the layout (the message lists what is), the stamps go back in the
    order recorded (`refuse_stamps_going_back`).
    """
    source = Path(path)
    topic = _absolute_topic(topic)
    wanted_fields = None if fields is None else list(fields)
    collector = _StateCollector(source, topic, joint, wanted_fields)
    scans = scan_bag(source, {topic: collector.add_batch}, {topic: CONTROLLER_STATE_TYPE})
    scans.require(topic, "--topic")
    return collector.trace(scans.files, scans.unclosed)


# --------------------------------------------------------------------------------------------
# Raw robot topics: JointState + JointTrajectory reference + Float64MultiArray PWM


@dataclass(frozen=True)
class RawTopics:
    """The robot's own topics a trial is rebuilt from (`read_raw_trial`).

    state       sensor_msgs/msg/JointState, the measured joints
    reference   trajectory_msgs/msg/JointTrajectory, what the controller tracked
    pwm         std_msgs/msg/Float64MultiArray, one command per joint; None: not recorded
    pwm_joints  the joint of each PWM value, for commands whose layout does not name them
    """

    state: str
    reference: str
    pwm: str | None = None
    pwm_joints: tuple[str, ...] | None = None

    def describe(self) -> str:
        pwm = self.pwm or "no PWM"
        return f"{self.state} + {self.reference} + {pwm}"


# What the controller's refusal reasons (`core.inputs.JointSelector.state`) mean, for the notes.
_STATE_REFUSALS = {"length_mismatch": "arrays of mismatched length", "duplicate_joint": "a joint named twice",
                   "non_finite": "a NaN or infinite position or velocity"}


class _JointStateCollector:
    """Keeps stamp, log time, position and velocity of one joint from each JointState the
    controller would take.

    JointStateDecoder parses the first message of each layout. A driver sends the same names
    every time, so its messages differ only in the stamp and the float values: the messages of a
    batch with the first one's size and the same bytes everywhere else (names, lengths, padding)
    have its layout, and the joint's values are gathered from all of them at once with numpy.

    Each state is checked as the controller checks it, by the controller's own
    `JointSelector.state` (for the one joint, without bounds: the bag carries no configuration
    to take max_position and max_velocity from): once per layout for what the layout fixes
    (names, array lengths), and for the values of each state whose joint's position or velocity
    is not finite (the only values it then refuses). A state it refuses is left out and counted
    by its reason in `refused`, with the controller's message of the first in `examples`.
    """

    def __init__(self, source: Path, topic: str, joint: str | None) -> None:
        self.source = source
        self.topic = topic
        self.joint = joint
        self.joints: tuple[str, ...] = ()
        self.decoder = JointStateDecoder()
        self.selector: JointSelector | None = None  # the controller's check, once the joint is known
        # per group of one layout: stamps [ns], log times [ns], position, velocity, arrival order
        self.blocks: list[tuple[np.ndarray, ...]] = []
        self.received = 0
        self.refused: dict[str, int] = {"missing_joint": 0}  # states left out, by the controller's reason
        self.examples: dict[str, str] = {}  # reason -> the controller's message for the first

    def _joint_index(self, names: tuple[str, ...]) -> int | None:
        if not self.joints:
            self.joints = names
            if self.joint is None and len(names) == 1:
                self.joint = names[0]
        # Several joints and no --joint: refused after the pass (`check_joint`), so that a
        # missing topic is reported first.
        return names.index(self.joint) if self.joint in names else None

    def check_joint(self) -> None:
        if self.joint is None:
            raise BagError(f"{self.source}: {self.topic} carries {len(self.joints)} joints "
                           f"({', '.join(self.joints) or 'none'}); choose one with --joint")

    def _refuse(self, rejection: InputRejected, count: int) -> None:
        self.refused[rejection.reason] = self.refused.get(rejection.reason, 0) + count
        self.examples.setdefault(rejection.reason, str(rejection))

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
        raw = np.frombuffer(buffer, dtype=np.uint8)
        pending = np.ones(starts.size, dtype=bool)
        lane = np.arange(8)
        while pending.any():
            waiting = np.flatnonzero(pending)
            start, size = int(starts[waiting[0]]), int(sizes[waiting[0]])
            payload = buffer[start : start + size]
            message = self._decode(payload, file)
            # Where the decoder's array views start in the payload [bytes]; the bytes that are
            # neither the stamp nor those values fix the layout.
            base = np.frombuffer(payload, dtype=np.uint8).__array_interface__["data"][0]
            offsets = [array.__array_interface__["data"][0] - base
                       for array in (message.position, message.velocity, message.effort)]
            structural = np.ones(size, dtype=bool)
            structural[4:12] = False  # stamp.sec, stamp.nanosec
            for offset, array in zip(offsets, (message.position, message.velocity, message.effort)):
                structural[offset : offset + 8 * array.size] = False
            layout_bytes = np.flatnonzero(structural)
            candidates = waiting[sizes[waiting] == size]
            same = (raw[starts[candidates, None] + layout_bytes] == raw[start + layout_bytes]).all(axis=1)
            matching = candidates[same]
            pending[matching] = False
            names = message.names
            if self._joint_index(names) is None:
                self.refused["missing_joint"] += matching.size
                continue
            if self.selector is None:
                self.selector = JointSelector([self.joint])
            # What the layout fixes (names, lengths), by the controller's check with finite values.
            try:
                self.selector.state(names, np.zeros(message.position.size), np.zeros(message.velocity.size),
                                    message.effort)
            except InputRejected as rejection:
                self._refuse(rejection, matching.size)
                continue
            index = int(self.selector.indices(names)[0])
            order = "<" if payload[1] == 1 else ">"
            at = starts[matching, None]
            sec = raw[at + 4 + lane[:4]].view(order + "i4").ravel().astype(np.int64)
            nanosec = raw[at + 8 + lane[:4]].view(order + "u4").ravel().astype(np.int64)
            position = raw[at + offsets[0] + 8 * index + lane].view(order + "f8").ravel().astype(np.float64)
            if message.velocity.size:
                velocity = raw[at + offsets[1] + 8 * index + lane].view(order + "f8").ravel().astype(np.float64)
                suspect = np.flatnonzero(~(np.isfinite(position) & np.isfinite(velocity)))
            else:  # a position-only driver sends no velocities (the controller estimates them)
                velocity = np.full(matching.size, math.nan)
                suspect = np.flatnonzero(~np.isfinite(position))
            # The values, for the states that can fail on them: the controller's check on each.
            kept = np.ones(matching.size, dtype=bool)
            for row in suspect.tolist():
                state = self._decode(buffer[int(starts[matching[row]]) : int(starts[matching[row]] + sizes[matching[row]])],
                                     file)
                try:
                    self.selector.state(state.names, state.position, state.velocity, state.effort)
                except InputRejected as rejection:
                    self._refuse(rejection, 1)
                    kept[row] = False
            self.blocks.append(tuple(column[kept] for column in (
                sec * 1_000_000_000 + nanosec, log_times[matching], position, velocity, self.received + matching)))
        self.received += starts.size

    def _decode(self, payload: bytes, file: Path):
        try:
            return self.decoder.decode(payload)
        except MalformedJointState as error:
            raise BagError(f"{self.source}: {self.topic} in {file.name}: not a JointState: {error}"
                           f"{not_cdr_hint(payload)}") from None

    def refusals(self) -> str:
        """The states the controller refuses, besides those without the joint, by reason, e.g.
        "2 length_mismatch (arrays of mismatched length, e.g. 2 names but 2 positions and 1
        velocities)"; "" when there are none."""
        known = list(_STATE_REFUSALS)
        reasons = sorted((reason for reason, count in self.refused.items() if reason != "missing_joint" and count),
                         key=lambda reason: known.index(reason) if reason in known else len(known))
        return ", ".join(f"{self.refused[reason]} {reason} ({_STATE_REFUSALS.get(reason, reason)}, e.g. "
                         f"{self.examples[reason]})" for reason in reasons)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """(stamps [ns], log times [ns], position [rad], velocity [rad/s]) in arrival order."""
        if not self.blocks:
            return tuple(np.empty(0, dtype) for dtype in (np.int64, np.int64, float, float))
        stamps, log_times, position, velocity, arrival = (np.concatenate(parts) for parts in zip(*self.blocks))
        order = np.argsort(arrival, kind="stable")
        return stamps[order], log_times[order], position[order], velocity[order]


class _TrajectoryCollector:
    """Keeps every JointTrajectory with its log time, in arrival order (references are few)."""

    def __init__(self, source: Path, topic: str) -> None:
        self.source = source
        self.topic = topic
        self.messages: list[tuple[int, DecodedTrajectory]] = []

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
        for start, size, log_time in zip(starts.tolist(), sizes.tolist(), log_times.tolist()):
            payload = buffer[start : start + size]
            try:
                self.messages.append((log_time, decode_joint_trajectory(payload)))
            except MalformedTrajectory as error:
                raise BagError(f"{self.source}: {self.topic} in {file.name}: not a JointTrajectory: {error}"
                               f"{not_cdr_hint(payload)}") from None


class _CommandCollector:
    """Keeps every value of each PWM command with its log time; the joint's column is chosen at
    the end (`column`), when the JointStates have said which joint is scored."""

    def __init__(self, source: Path, topic: str) -> None:
        self.source = source
        self.topic = topic
        # per layout: (layout, log times (M,) int64, values (M, count) float64, arrival (M,) int64)
        self.blocks: list[tuple[CdrLayout, np.ndarray, np.ndarray, np.ndarray]] = []
        self.received = 0

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
        for layout, matching in _layout_groups(buffer, starts, sizes, f"{self.source}: {self.topic} in {file.name}"):
            values = _gather_floats(buffer, starts[matching], layout.data_start + 8 * np.arange(layout.count),
                                    layout.float_dtype)
            self.blocks.append((layout, log_times[matching], values, self.received + matching))
        self.received += starts.size

    def _index(self, layout: CdrLayout, joint: str, pwm_joints: tuple[str, ...] | None, notes: list[str]) -> int:
        """Which element of the data is `joint`'s command (see `read_raw_trial`)."""
        label = layout.dims[0].label if layout.dims else ""
        values = layout.count - layout.data_offset
        where = f"{self.source}: {self.topic}"
        names = _names(label) if label else []
        if joint in names:
            index = names.index(joint)
        elif pwm_joints is not None:
            if joint not in pwm_joints:
                raise BagError(f"{where}: --pwm-joints {','.join(pwm_joints)} does not name joint {joint!r}")
            if len(pwm_joints) != values:
                raise BagError(f"{where}: --pwm-joints names {len(pwm_joints)} joint(s) but the commands "
                               f"carry {values} value(s)")
            index = pwm_joints.index(joint)
        elif values == 1:
            index = 0
            if label:
                notes.append(f"{self.topic}: took the only value of each command as {joint}'s "
                             f"(its layout label {label!r} does not name {joint})")
        else:
            described = f"dim[0].label {label!r}" if label else "no dim[0].label"
            raise BagError(f"{where}: commands carry {values} values and their layout ({described}) does not "
                           f"name joint {joint!r}; say which value is which with --pwm-joints a,b,c")
        if layout.data_offset + index >= layout.count:
            raise BagError(f"{where}: the layout puts {joint} at element {layout.data_offset + index} but "
                           f"the message has {layout.count}")
        return layout.data_offset + index

    def column(self, joint: str, pwm_joints: tuple[str, ...] | None, notes: list[str]
               ) -> tuple[np.ndarray, np.ndarray]:
        """(log times (C,) int64 [ns], joint's PWM (C,) [-]), sorted by log time, ties in arrival order."""
        indices: dict[bytes, int] = {}
        log_times, values, arrivals = [], [], []
        for layout, times, block, arrival in self.blocks:
            key = layout.prefix
            if key not in indices:
                indices[key] = self._index(layout, joint, pwm_joints, notes)
            log_times.append(times)
            values.append(block[:, indices[key]])
            arrivals.append(arrival)
        times, command, arrival = (np.concatenate(parts) for parts in (log_times, values, arrivals))
        order = np.lexsort((arrival, times))
        return times[order], command[order]


def raw_joints(path: str | Path, *, state_topic: str, reference_topic: str) -> tuple[str, ...]:
    """The joints a raw trial can be rebuilt for (`read_raw_trial`): those of the JointStates
    (of the first message; all of them for one joint) that a reference names, in the order the
    references name them. One pass over the two topics; raises BagError as `read_raw_trial`
    does, and when no reference names a joint of the states."""
    source = Path(path)
    state, reference = _absolute_topic(state_topic), _absolute_topic(reference_topic)
    states = _JointStateCollector(source, state, None)
    references = _TrajectoryCollector(source, reference)
    scans = scan_bag(source, {state: states.add_batch, reference: references.add_batch},
                     {state: JOINT_STATE_TYPE, reference: JOINT_TRAJECTORY_TYPE})
    scans.require(state, "--state-topic")
    scans.require(reference, "--reference-topic")
    if len(states.joints) == 1:
        return states.joints
    named = dict.fromkeys(name for _, message in references.messages for name in message.joint_names)
    joints = tuple(name for name in named if name in states.joints)
    if not joints:
        raise BagError(f"{source}: no reference on {reference} names a joint of {state} "
                       f"({', '.join(states.joints) or 'none'}); choose one with --joint")
    return joints


def read_raw_trial(
    path: str | Path,
    *,
    state_topic: str,
    reference_topic: str,
    pwm_topic: str | None = None,
    joint: str | None = None,
    pwm_joints: Sequence[str] | None = None,
    controller_state_topic: str | None = CONTROLLER_STATE_TOPIC,
    reference_start: float | None = None,
) -> Trace:
    """Rebuild one joint's trial from a robot's own topics, as the controller saw it.

    path             a bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml
    state_topic      sensor_msgs/msg/JointState topic, e.g. /qarm/joint_states
    reference_topic  trajectory_msgs/msg/JointTrajectory topic, e.g. /reference
    pwm_topic        std_msgs/msg/Float64MultiArray commands, one value per joint; None if not recorded
    joint            the joint to score; needed when the JointStates carry several
    pwm_joints       the joint of each command value, for commands whose layout does not name them
    controller_state_topic  our controller's state topic in the same bag (std_msgs/msg/
                     Float64MultiArray, `core.state_layout`), read only to find where the
                     controller started each unstamped reference; a bag without it (or with
                     another type there) is read without it; None: not used
    reference_start  [s] where the bag's one unstamped reference started, counted from the
                     header stamp of the bag's first JointState of the joint (the states' clock,
                     negative if it started before the recording); for bags of another
                     controller; None: found from the bag

    Returns a Trace with RAW_FIELDS (pwm only with pwm_topic), one sample per JointState, in the
    order recorded, and a BagOrigin as `origin`; stamp [s] counts from the first sample
    (`origin.stamp_origin_ns`):

    - stamp: the JointState header stamp, exact in integer ns until the first is subtracted (a
      bag whose states are all unstamped is timed by log time). Stamps that go back in the order
      recorded are refused (`refuse_stamps_going_back`). A repeated stamp is dropped (the
      controller makes no new step for it), as are the states the controller refuses, checked
      by its own `core.inputs.JointSelector.state` for the joint (without the joint, the joint
      named twice, arrays of mismatched length, a NaN or infinite position or velocity; not its
      max_position/max_velocity bounds, which are in its configuration, not in the bag): each
      counted by the controller's reason in `origin.notes`.
    - reference: sampled as the controller samples it, with `core.inputs.SampledTrajectory`,
      at τ = t − t0; between points the last point at or before τ is held, past the end its
      position at rest (a one-point trajectory is a setpoint). A reference with a header stamp
      applies to the states logged at or after it, t0 its stamp. An unstamped one (stamp 0:
      "start on receipt") is started by the controller at its first step that uses it, t0 the
      stamp of the JointState that step answers (`nodes.reference_clock`), which can be seconds
      after the reference was logged (a controller started late, or waiting for the driver's
      states); it applies from that state on. That state is, in order: `reference_start`; from
      the controller state, the t0 that reproduces its recorded reference over its steps at or
      after the latest state logged before the reference (`_start_from_steps`: one of the first
      of those steps, or, when the recorder joined after the controller had started it, found
      from the recorded reference's first change); the one the first command logged after the
      reference answers (the latest state logged at or before it; to within a step for a switch
      while the controller runs, and wrong for a recording that began after the controller had
      started it: give `reference_start` then); else, with neither topic, the first state
      logged after the reference, assumed (a note says so). States before the first reference
      starts are dropped (nothing was tracked yet). A reference the controller would refuse (no
      such joint, bad lengths, NaN, decreasing times) is skipped and the previous one kept.
    - error: position − reference (the controller's e).
    - pwm: the latest command logged at or before each state's log time, i.e. the command in
      force when the joint was measured (the one computed from that measurement comes after
      it). Float64MultiArray has no header, so log time is the only time it has. PWM 0 before
      the first command: a driver applies no torque until commanded (a note says so when more
      than the first state has no command). The joint's value is found
      by the layout's dim[0].label if it names the joint (comma-separated, as our controller
      writes it), else by `pwm_joints`, else it is the only value.

    What was dropped or assumed is listed in `origin.notes`. Raises BagError as `read_controller_state`
    does (a missing topic is a MissingTopic naming it and listing the bag's topics), and when
    --joint is needed, the joint is not in the messages, no state follows a usable reference, or
    `reference_start` is given for a bag with no or several unstamped references.
    """
    source = Path(path)
    topics = RawTopics(_absolute_topic(state_topic), _absolute_topic(reference_topic),
                       _absolute_topic(pwm_topic) if pwm_topic else None,
                       tuple(pwm_joints) if pwm_joints else None)
    named = [topic for topic in (topics.state, topics.reference, topics.pwm) if topic]
    if len(set(named)) != len(named):
        raise BagError(f"{source}: the state, reference and PWM topics must differ, got {', '.join(named)}")
    states = _JointStateCollector(source, topics.state, joint)
    references = _TrajectoryCollector(source, topics.reference)
    sinks: dict[str, BatchSink] = {topics.state: states.add_batch, topics.reference: references.add_batch}
    expected = {topics.state: JOINT_STATE_TYPE, topics.reference: JOINT_TRAJECTORY_TYPE}
    commands = None
    if topics.pwm:
        commands = _CommandCollector(source, topics.pwm)
        sinks[topics.pwm] = commands.add_batch
        expected[topics.pwm] = CONTROLLER_STATE_TYPE
    steps = None
    if controller_state_topic is not None and _absolute_topic(controller_state_topic) not in named:
        steps = _ControllerSteps(source, _absolute_topic(controller_state_topic), joint)
        sinks[steps.topic] = steps.add_batch
        expected[steps.topic] = CONTROLLER_STATE_TYPE
    scans = scan_bag(source, sinks, expected, optional=() if steps is None else (steps.topic,))
    scans.require(topics.state, "--state-topic")
    scans.require(topics.reference, "--reference-topic")
    if topics.pwm:
        scans.require(topics.pwm, "--pwm-topic")
    states.check_joint()
    if reference_start is not None and not math.isfinite(reference_start):
        raise BagError(f"{source}: the reference start must be a finite number of seconds, got {reference_start}")
    return _raw_series(source, topics, scans, states, references, commands, steps, reference_start)


class _ControllerSteps(_StateCollector):
    """The stamps (and the recorded reference of the joint) of our controller's steps, from its
    state topic in a raw bag, to find where it started each unstamped reference. A topic that
    turns out not to be our controller state's (another layout) is set aside, not an error."""

    def __init__(self, source: Path, topic: str, joint: str | None) -> None:
        super().__init__(source, topic, joint, (STAMP_FIELD, "reference"))
        self.unusable: str | None = None

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
        if self.unusable is not None:
            return
        try:
            super().add_batch(buffer, starts, sizes, log_times, file)
        except BagError as error:
            self.unusable = str(error)
            self.blocks.clear()

    def stamps_and_reference(self, joint: str) -> tuple[np.ndarray, np.ndarray | None] | None:
        """(step stamps [s] (S,) sorted, the joint's recorded reference [rad] (S,) or None when
        the controller state is of another joint), or None without usable steps."""
        if self.unusable is not None or not self.blocks:
            return None
        trace = self.trace((), {})
        return trace["stamp"], trace["reference"] if trace.joint == joint else None


# Where an unstamped reference's start came from (`_reference_starts`), for the note.
_START_SOURCES = {"option": "--reference-start", "steps": "the controller state", "command": "the first command"}
# How many of our controller's steps after the latest state logged before a reference are
# tried as its first step (the loader decodes a reference within a few steps), and as many
# starts before the recording; the steps compared: up to the recorded reference's first change
# and this many after it, of at most _MAX_FIT_STEPS (bounds the fit's memory: 64 · 2 · 20,000).
_FIRST_STEP_CANDIDATES = 64
_FIT_MARGIN_STEPS = 2000
_MAX_FIT_STEPS = 20_000


def _reference_starts(accepted: Sequence[tuple[int, int, SampledTrajectory]], stamps: np.ndarray,
                      log_times: np.ndarray, steps: tuple[np.ndarray, np.ndarray | None] | None,
                      command_logs: np.ndarray | None, reference_start: float | None, source: Path,
                      reference_topic: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(t0 [ns] (R,), first stamp of each reference's reign [ns] (R,), the sources used) of the
    accepted references (log time [ns], header stamp [ns], trajectory), in log order; states
    sorted by stamp: stamps, log_times (N,) [ns]. See `read_raw_trial` for the rules."""
    # The first state (in stamp order) logged at or after x, and the latest logged at or before
    # x, exact whatever the order of the log times: through their running max and min.
    logged_by = np.maximum.accumulate(log_times)
    logged_from = np.minimum.accumulate(log_times[::-1])[::-1]
    never = np.iinfo(np.int64).max

    def first_logged_after(x: int) -> int:
        k = int(np.searchsorted(logged_by, x, side="left"))
        return int(stamps[k]) if k < stamps.size else never

    def latest_logged_before(x: int) -> int | None:
        k = int(np.searchsorted(logged_from, x, side="right")) - 1
        return int(stamps[k]) if k >= 0 else None

    unstamped = [k for k, (_, stamp_ns, _) in enumerate(accepted) if stamp_ns == 0]
    if reference_start is not None and len(unstamped) != 1:
        raise BagError(f"{source}: --reference-start gives the start of one unstamped reference, but "
                       f"{reference_topic} has {len(unstamped)} usable unstamped reference(s)")
    starts = np.empty(len(accepted), dtype=np.int64)
    begins = np.empty(len(accepted), dtype=np.int64)
    sources = []
    for k, (log_time, stamp_ns, trajectory) in enumerate(accepted):
        if stamp_ns:
            starts[k], begins[k] = stamp_ns, first_logged_after(log_time)
            continue
        waiting = latest_logged_before(log_time)
        lower = int(stamps[0]) if waiting is None else waiting
        start, how = None, None
        if reference_start is not None:
            start, how = int(stamps[0]) + round(reference_start * 1e9), "option"
        if start is None and steps is not None:
            start, how = _start_from_steps(trajectory, lower, *steps, stamps), "steps"
        if start is None and command_logs is not None:
            c = int(np.searchsorted(command_logs, log_time, side="right"))
            answered = latest_logged_before(int(command_logs[c])) if c < command_logs.size else None
            if answered is not None:
                start, how = max(answered, lower), "command"
        if start is None:  # (a setpoint's start moves nothing but where it begins: not worth a note)
            start, how = first_logged_after(log_time), "assumed" if len(trajectory) > 1 else "setpoint"
        starts[k] = begins[k] = start
        sources.append(how)
    return starts, np.maximum.accumulate(begins), sources


def _start_from_steps(trajectory: SampledTrajectory, lower_ns: int, step_stamps: np.ndarray,
                      step_reference: np.ndarray | None, stamps: np.ndarray) -> int | None:
    """t0 [ns] of an unstamped `trajectory` from our controller's steps at or after the state
    `lower_ns` [ns] (stamps [s] and recorded reference [rad] of the joint; None: of another
    joint, then the first step's stamp): the t0 whose samples of the trajectory are the recorded
    reference over the steps up to a little past its first change. Tried: the first steps'
    stamps (the controller started it at one of them), then, for a controller that started it
    before the recording did, the starts that put the first change at a point where the
    trajectory takes that value; fewest mismatches wins, the earliest on a tie. None: no step
    at or after `lower_ns`."""
    # The controller writes its control time [ns] · 1e-9: compared as it computed them.
    first = int(np.searchsorted(step_stamps, lower_ns * 1e-9 - 5e-7, side="left"))
    if first >= step_stamps.size:
        return None
    steps = _state_stamps(step_stamps[first : first + _MAX_FIT_STEPS], stamps)
    if step_reference is None:
        return int(steps[0])
    recorded = step_reference[first : first + steps.size]
    times, positions = trajectory.times_ns, trajectory.positions[:, 0]
    candidates = steps[:_FIRST_STEP_CANDIDATES]
    changes = np.flatnonzero(recorded[1:] != recorded[:-1]) + 1
    window = _FIT_MARGIN_STEPS
    if changes.size:
        change = int(changes[0])
        window += change
        run_starts = np.flatnonzero((positions == recorded[change]) & np.r_[True, positions[1:] != positions[:-1]])
        candidates = np.concatenate((candidates, steps[change] - times[run_starts[:_FIRST_STEP_CANDIDATES]]))
    steps, recorded = steps[:window], recorded[:window]
    index = np.searchsorted(times, steps[None, :] - candidates[:, None], side="right") - 1
    mismatches = (positions[np.maximum(index, 0)] != recorded).sum(axis=1)
    best = int(np.argmin(mismatches))
    at_steps = min(_FIRST_STEP_CANDIDATES, steps.size)  # the candidates that are step stamps
    if mismatches[best] == 0 or candidates.size == at_steps:
        return int(candidates[best])
    # A start before the recording lies between the best such candidate and up to a point
    # interval earlier (the first change came that long after the point it shows): the point
    # each step recorded is the predicted one or a neighbour with its value, and τ ≥ that
    # point's time wherever it begins a run of its value. The latest t0 under those bounds puts
    # every step at the point it recorded.
    before = at_steps + int(np.argmin(mismatches[at_steps:]))
    held = np.maximum(index[before], 0)
    matched = positions[held] == recorded
    for shift in (1, -1):
        neighbour = np.clip(held + shift, 0, times.size - 1)
        found = ~matched & (positions[neighbour] == recorded)
        held[found], matched = neighbour[found], matched | found
    begins_run = matched & ((held == 0) | (positions[held] != positions[np.maximum(held - 1, 0)]))
    if not begins_run.any():
        return int(candidates[best])
    refined = int(np.min(steps[begins_run] - times[held[begins_run]]))
    again = positions[np.maximum(np.searchsorted(times, steps - refined, side="right") - 1, 0)] != recorded
    return refined if again.sum() < mismatches[best] else int(candidates[best])


def _state_stamps(seconds: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """(S,) int64 [ns]: each time [s] as the nearest state stamp when one is within 1 µs (the
    float's rounding of a wall-clock stamp is ~0.24 µs), else rounded to ns."""
    target = np.round(seconds * 1e9).astype(np.int64)
    k = np.clip(np.searchsorted(stamps, target), 1, max(stamps.size - 1, 1))
    below, above = stamps[np.minimum(k - 1, stamps.size - 1)], stamps[np.minimum(k, stamps.size - 1)]
    nearest = np.where(np.abs(above - target) < np.abs(target - below), above, below)
    return np.where(np.abs(nearest - target) <= 1000, nearest, target)


def _first_state_after(stamps: np.ndarray, log_times: np.ndarray, log_time: int) -> int:
    """The stamp [ns] of the first state (in stamp order) logged at or after `log_time` [ns]
    (the last state's when none is)."""
    logged = np.flatnonzero(log_times >= log_time)
    return int(stamps[logged[0]] if logged.size else stamps[-1])


def _raw_series(source: Path, topics: RawTopics, scans: BagScan, states: _JointStateCollector,
                references: _TrajectoryCollector, commands: _CommandCollector | None,
                steps: _ControllerSteps | None, reference_start: float | None) -> Trace:
    notes: list[str] = []
    joint = states.joint
    stamps, log_times, position, velocity = states.arrays()
    if stamps.size == 0:
        if not states.refusals():
            raise BagError(f"{source}: no joint {joint!r} in {topics.state}; its joints: {', '.join(states.joints)}")
        without = states.refused["missing_joint"]
        raise BagError(f"{source}: no usable JointState on {topics.state}: the controller refuses every one"
                       f"{f' with joint {joint}' if without else ''}: {states.refusals()}")
    if not stamps.any():
        stamps = log_times.copy()
        notes.append(f"{topics.state}: the JointStates are unstamped (zero): timed by log time")
    refuse_stamps_going_back(stamps, 1e-9, f"{source}: {topics.state}", "JointState")
    first_of_stamp = np.concatenate(([True], np.diff(stamps) > 0))

    accepted: list[tuple[int, int, SampledTrajectory]] = []  # (log time, header stamp, trajectory)
    selector = JointSelector([joint])
    for log_time, message in sorted(references.messages, key=lambda item: item[0]):
        try:
            trajectory = trajectory_from_points(message.joint_names, selector, message.times_ns, message.positions,
                                                message.velocities, message.accelerations)
        except InputRejected as rejection:
            notes.append(f"{topics.reference}: skipped a reference logged at {log_time * 1e-9:.6f} s, as the "
                         f"controller would: {rejection}")
            continue
        accepted.append((log_time, message.stamp_ns, trajectory))
    if not accepted:
        raise BagError(f"{source}: no usable reference on {topics.reference} for joint {joint}: {notes[-1]}")
    command_column = commands.column(joint, topics.pwm_joints, notes) if commands is not None else None
    t0s, begins, start_sources = _reference_starts(
        accepted, stamps, log_times, steps.stamps_and_reference(joint) if steps is not None else None,
        command_column[0] if command_column is not None else None, reference_start, source, topics.reference)
    found = [how for how in start_sources if how in _START_SOURCES]
    unstamped_t0s = [int(t0) for (_, stamp_ns, _), t0 in zip(accepted, t0s) if not stamp_ns]
    first_logged = [_first_state_after(stamps, log_times, log_time) for log_time, stamp_ns, _ in accepted
                    if not stamp_ns][:1]
    if found and unstamped_t0s[0] != first_logged[0]:  # (said when the start is not the obvious one)
        # How late the first one started, on the states' clock: after the first state logged after it.
        delay = (unstamped_t0s[0] - first_logged[0]) * 1e-9
        how = ", ".join(f"{found.count(key)} from {text}" for key, text in _START_SOURCES.items() if key in found)
        notes.append(f"{topics.reference}: {len(found)} unstamped reference(s) started at the controller's first "
                     f"step with them ({how}); the first {delay:.3f} s after the first state logged after it")
    if "assumed" in start_sources:
        notes.append(f"{topics.reference}: {start_sources.count('assumed')} unstamped reference(s) assumed to start "
                     "at the first state logged after them: the bag has neither the controller state nor the "
                     "commands to tell (--reference-start gives it)")
    which = np.searchsorted(begins, stamps, side="right") - 1
    scored = np.flatnonzero(first_of_stamp & (which >= 0))
    if scored.size == 0:
        raise BagError(f"{source}: no JointState on {topics.state} is logged after the first reference on "
                       f"{topics.reference} starts; nothing was tracked")

    # The reference at each scored state, by the controller's own lookup. States are in stamp
    # order; a stable sort by reference keeps that order within each reference.
    by_reference = scored[np.argsort(which[scored], kind="stable")]
    groups = np.split(by_reference, np.flatnonzero(np.diff(which[by_reference])) + 1)
    reference = np.empty(stamps.size)
    reference_velocity = np.empty(stamps.size)
    for members in groups:
        _, _, trajectory = accepted[int(which[members[0]])]
        t0 = int(t0s[int(which[members[0]])])
        at = trajectory.at
        for k, stamp in zip(members.tolist(), stamps[members].tolist()):
            q_ref, qd_ref, _ = at(stamp - t0)
            reference[k] = q_ref[0]
            reference_velocity[k] = qd_ref[0]

    arrays = {
        "stamp": metrics.elapsed_seconds(stamps[scored]),
        "reference": reference[scored],
        "reference_velocity": reference_velocity[scored],
        "position": position[scored],
        "velocity": velocity[scored],
    }
    arrays["error"] = arrays["position"] - arrays["reference"]
    if command_column is not None:
        command_logs, command_values = command_column
        latest = np.searchsorted(command_logs, log_times[scored], side="right") - 1
        arrays["pwm"] = np.where(latest >= 0, command_values[np.maximum(latest, 0)], 0.0)
        # The first state always precedes the first command (computed from it): only more is news.
        if (latest < 0).sum() > 1:
            notes.append(f"{topics.pwm}: PWM 0 for the {int((latest < 0).sum())} state(s) before the first command")
    dropped = {
        "before the first reference started": int(((which < 0) & first_of_stamp).sum()),
        "with a repeated stamp": int((~first_of_stamp).sum()),
        f"without joint {joint}": states.refused["missing_joint"],
    }
    refused = sum(count for reason, count in states.refused.items() if reason != "missing_joint")
    dropped_text = ", ".join([f"{count} {why}" for why, count in dropped.items() if count]
                             + ([f"{refused} the controller refuses: {states.refusals()}"] if refused else []))
    if dropped_text:
        notes.insert(0, f"{topics.state}: scored {scored.size} JointStates; left out {dropped_text}")
    for column in arrays.values():
        column.setflags(write=False)
    origin = BagOrigin(source=source, topic=topics.state, joints=states.joints, available_fields=tuple(arrays),
                       files=tuple(scans.files), unclosed_files=scans.unclosed, raw_topics=topics,
                       stamp_origin_ns=int(stamps[scored[0]]), notes=tuple(notes))
    return Trace(arrays, joint=joint, origin=origin)


__all__ = [
    "CONTROLLER_STATE_TOPIC",
    "CONTROLLER_STATE_TYPE",
    "JOINT_STATE_TYPE",
    "JOINT_TRAJECTORY_TYPE",
    "LOSS_BOUND_METADATA",
    "RAW_FIELDS",
    "BagError",
    "BagOrigin",
    "DecodedTrajectory",
    "MissingTopic",
    "NothingReadable",
    "RawTopics",
    "UnclosedFile",
    "bag_files",
    "decode_joint_trajectory",
    "load_metadata",
    "printable",
    "raw_joints",
    "read_controller_state",
    "read_raw_trial",
    "topics",
]
