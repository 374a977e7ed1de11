"""Decode a serialized trajectory_msgs/msg/JointTrajectory (plain CDR) straight into arrays.

Why by hand: a 62 s reference at 500 Hz has 31,000 points. rclpy turns the serialized message
into 31,000 JointTrajectoryPoint objects, each with four array.array and a Duration (≈0.4 s,
holding the GIL nearly all the time: a 2 ms thread beside it was stopped for 20 ms at a time),
and the controller then gathers them point by point (≈90 ms more). Here the points are not objects at all: when every
point has the same sequence lengths (what any generated trajectory looks like) the whole point
sequence is one strided array of the payload, and each field is read with one numpy copy.
Measured (`benchmarks/reference_switch.py`, one joint, decode + checks + SampledTrajectory):
31,000 points in 1.2 ms against 416 ms for rclpy's deserialize_message + trajectory_from_points;
300,000 points in 14 ms against 4.7 s (and +28 MiB peak resident memory against +356 MiB).
Other messages (lengths that differ between points) go through a per-point loop: 330 ms for
31,000 points. No rclpy import, so it runs on any thread without touching ROS.

Plain CDR (XCDR1): a 4-byte encapsulation header (0x00 0x01 little-endian, 0x00 0x00
big-endian, 2 option bytes), then the fields, each primitive aligned to its own size counted
from the end of the header:
    header:      int32 stamp.sec, uint32 stamp.nanosec, string frame_id
    joint_names: sequence<string>
    points:      uint32 count, then per point
                   sequence<double> positions, velocities, accelerations, effort
                   int32 time_from_start.sec, uint32 time_from_start.nanosec
A string is uint32 length (with the NUL) + bytes; a sequence is uint32 count + elements, the
float64 elements aligned to 8 (an empty sequence has no padding after its count, as Fast-CDR
writes it). Payloads may carry trailing bytes after the message (rclpy's serializer leaves
some); they are ignored.

Why one stride fits all points but the first: a point's four counts sit at 4-aligned offsets
and its doubles at 8-aligned ones. After the first non-empty float64 sequence the offset is a
multiple of 8 whatever the point started at, so where a point ends (mod 8) depends only on its
lengths, not on where it began. Point 0 starts wherever the joint names left off; points 1, 2, …
all start at the same offset mod 8, so with equal lengths they have one size and one layout
(the padding repeats with a period of one point). Point 0 is read on its own.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import NamedTuple, Union

import numpy as np

from rbf_controller.core.inputs import JointSelector, SampledTrajectory, checked_reference

#: Per-point values of one field: an (M, L) float64 array when all M points carry L values, else
#: a list of M 1-D float64 arrays (lengths differ between points).
PointValues = Union[np.ndarray, list]

FIELDS = ("positions", "velocities", "accelerations", "effort")
MIN_POINT_SIZE = 4 * 4 + 8  # four empty sequences and a Duration [bytes]
# Points per unit of work between calls of `pause`: ~0.5 ms of Python-int creation for the
# bisect list on this machine (40 ns per int), or a few ms of the per-point loop.
CHUNK_POINTS = 16_384
LOOP_CHUNK_POINTS = 64  # ≈0.5 ms of the per-point loop


class MalformedTrajectory(ValueError):
    """The payload is not a plain-CDR JointTrajectory; the message says where it breaks."""


class DecodedTrajectory(NamedTuple):
    """One JointTrajectory as arrays.

    stamp_ns      header.stamp [ns] (0: unstamped)
    frame_id      header.frame_id
    joint_names   the names, in the order of the values in each point
    times_ns      (M,) int64, time_from_start of each point [ns]
    positions, velocities, accelerations, effort
                  PointValues [rad, rad/s, rad/s², N·m], native-endian float64 (a list's
                  arrays may be read-only views of the payload)
    """

    stamp_ns: int
    frame_id: str
    joint_names: tuple[str, ...]
    times_ns: np.ndarray
    positions: PointValues
    velocities: PointValues
    accelerations: PointValues
    effort: PointValues

    @property
    def point_count(self) -> int:
        return len(self.times_ns)


class _Format(NamedTuple):
    i32: struct.Struct
    u32: struct.Struct
    duration: struct.Struct  # int32 sec, uint32 nanosec
    f64: np.dtype
    u32_dtype: np.dtype
    i32_dtype: np.dtype


_LITTLE = _Format(struct.Struct("<i"), struct.Struct("<I"), struct.Struct("<iI"),
                  np.dtype("<f8"), np.dtype("<u4"), np.dtype("<i4"))
_BIG = _Format(struct.Struct(">i"), struct.Struct(">I"), struct.Struct(">iI"),
               np.dtype(">f8"), np.dtype(">u4"), np.dtype(">i4"))
_NATIVE_F8 = np.dtype("=f8")


class _Reader:
    """Positions are relative to the end of the encapsulation header (CDR's alignment origin)."""

    def __init__(self, payload: bytes) -> None:
        size = len(payload)
        if size < 4 or payload[0] != 0 or payload[1] not in (0, 1):
            raise MalformedTrajectory(f"not plain CDR: header {bytes(payload[:4]).hex() or 'missing'}")
        self.payload = payload
        self.size = size
        self.end = size - 4
        self.format = _LITTLE if payload[1] == 1 else _BIG

    def u32_at(self, position: int, what: str) -> tuple[int, int]:
        """(uint32 at the next 4-aligned position, position after it)."""
        position = (position + 3) & ~3
        if position + 4 > self.end:
            raise MalformedTrajectory(f"payload of {self.size} bytes ends before the {what} at byte {position + 4}")
        return self.format.u32.unpack_from(self.payload, 4 + position)[0], position + 4

    def string_at(self, position: int, what: str) -> tuple[str, int]:
        length, position = self.u32_at(position, f"length of {what}")
        if position + length > self.end:
            raise MalformedTrajectory(f"payload of {self.size} bytes ends inside {what} "
                                      f"({length} bytes from byte {position + 4})")
        # The last byte is the NUL; an (improper) zero length reads as an empty string.
        text = bytes(self.payload[4 + position:4 + position + max(length - 1, 0)]).decode("utf-8", "replace")
        return text, position + length

    def doubles_at(self, position: int, what: str) -> tuple[np.ndarray, int]:
        count, position = self.u32_at(position, f"count of {what}")
        if count:
            position = (position + 7) & ~7
            if 8 * count > self.end - position:
                raise MalformedTrajectory(f"payload of {self.size} bytes is too short for {count} {what} "
                                          f"values from byte {position + 4}")
        values = np.frombuffer(self.payload, dtype=self.format.f64, count=count, offset=4 + position)
        return values.astype(_NATIVE_F8, copy=False), position + 8 * count

    def point_at(self, position: int, index: int) -> tuple[list[np.ndarray], int, int]:
        """([positions, velocities, accelerations, effort], time_from_start [ns], position after)."""
        values = []
        for field in FIELDS:
            array, position = self.doubles_at(position, f"point {index} {field}")
            values.append(array)
        position = (position + 3) & ~3
        if position + 8 > self.end:
            raise MalformedTrajectory(f"payload of {self.size} bytes ends inside point {index} "
                                      f"time_from_start at byte {position + 4}")
        sec, nanosec = self.format.duration.unpack_from(self.payload, 4 + position)
        return values, sec * 1_000_000_000 + nanosec, position + 8


class _PointLayout(NamedTuple):
    """Byte offsets inside one point that starts at a given offset mod 8."""

    count_offsets: tuple[int, ...]  # of the four uint32 counts
    data_offsets: tuple[int, ...]   # of the first float64 of each sequence
    duration_offset: int
    size: int


def _point_layout(start: int, lengths: Sequence[int]) -> _PointLayout:
    position = start
    counts, data = [], []
    for length in lengths:
        position = (position + 3) & ~3
        counts.append(position - start)
        position += 4
        if length:
            position = (position + 7) & ~7
        data.append(position - start)
        position += 8 * length
    position = (position + 3) & ~3
    return _PointLayout(tuple(counts), tuple(data), position - start, position + 8 - start)


def decode_trajectory(payload: bytes, pause: Callable[[], None] | None = None) -> DecodedTrajectory:
    """Decode a serialized JointTrajectory; raises MalformedTrajectory where it breaks.

    Nothing is allocated from a declared length before it was checked against the bytes there
    are. `pause`, if given, is called between chunks of the per-point loop and of freeing what
    it made (the loader passes a GIL release; the strided path is a few numpy calls and needs
    none).
    """
    reader = _Reader(payload)
    if reader.end < 8:
        raise MalformedTrajectory(f"payload of {reader.size} bytes ends inside the header stamp")
    sec, nanosec = reader.format.duration.unpack_from(payload, 4)
    frame_id, position = reader.string_at(8, "frame_id")
    name_count, position = reader.u32_at(position, "count of joint_names")
    if name_count > (reader.end - position) // 4:  # each name takes at least its length field
        raise MalformedTrajectory(f"{name_count} joint names cannot fit in {reader.size} bytes")
    names = []
    for index in range(name_count):
        name, position = reader.string_at(position, f"joint name {index}")
        names.append(name)
    point_count, position = reader.u32_at(position, "count of points")
    if point_count > (reader.end - position) // MIN_POINT_SIZE:
        raise MalformedTrajectory(f"{point_count} points cannot fit in {reader.size} bytes "
                                  f"(at least {MIN_POINT_SIZE} bytes each from byte {position + 4})")
    header = ((sec * 1_000_000_000 + nanosec), frame_id, tuple(names))
    if point_count == 0:
        empty = np.empty((0, 0))
        return DecodedTrajectory(*header, np.empty(0, dtype=np.int64), empty, empty, empty, empty)
    first_values, first_time, position = reader.point_at(position, 0)
    uniform = _decode_uniform_points(reader, position, point_count, first_values, first_time)
    if uniform is not None:
        return DecodedTrajectory(*header, *uniform)
    return DecodedTrajectory(*header, *_decode_points_one_by_one(reader, position, point_count,
                                                                 first_values, first_time, pause))


def _decode_uniform_points(reader: _Reader, position: int, point_count: int, first_values: list[np.ndarray],
                           first_time: int) -> tuple | None:
    """Points 1..M-1 as strided views, if they all have point 0's lengths and fit; else None."""
    lengths = [len(values) for values in first_values]
    rest = point_count - 1
    position = (position + 3) & ~3  # where point 1 starts
    layout = _point_layout(position, lengths)
    if rest and (layout.size % 8 or layout.size * rest > reader.end - position):
        # A size that is not a multiple of 8 would move the next point's padding (cannot happen
        # by the reasoning in the module docstring; kept as a guard). Not fitting: lengths vary,
        # or the payload is cut; the loop tells which.
        return None
    fmt, payload, base = reader.format, reader.payload, 4 + position

    def strided(offset: int, dtype: np.dtype, width: int | None = None) -> np.ndarray:
        shape, strides = ((rest,), (layout.size,)) if width is None else ((rest, width), (layout.size, 8))
        return np.ndarray(shape, dtype=dtype, buffer=payload, offset=base + offset, strides=strides)

    for count_offset, length in zip(layout.count_offsets, lengths):
        if rest and not (strided(count_offset, fmt.u32_dtype) == length).all():
            return None
    times = np.empty(point_count, dtype=np.int64)
    times[0] = first_time
    if rest:
        np.multiply(strided(layout.duration_offset, fmt.i32_dtype), 1_000_000_000, out=times[1:], dtype=np.int64)
        times[1:] += strided(layout.duration_offset + 4, fmt.u32_dtype)
    fields = []
    for data_offset, length, first in zip(layout.data_offsets, lengths, first_values):
        values = np.empty((point_count, length))
        values[0] = first
        if rest and length:
            values[1:] = strided(data_offset, fmt.f64, length)  # one copy (and byte swap) per field
        fields.append(values)
    return (times, *fields)


def _decode_points_one_by_one(reader: _Reader, position: int, point_count: int, first_values: list[np.ndarray],
                              first_time: int, pause: Callable[[], None] | None) -> tuple:
    per_field: list[list[np.ndarray]] = [[values] for values in first_values]
    times = [first_time]
    try:
        for index in range(1, point_count):
            if pause is not None and index % LOOP_CHUNK_POINTS == 0:
                pause()
            values, time_ns, position = reader.point_at(position, index)
            times.append(time_ns)
            for column, array in zip(per_field, values):
                column.append(array)
    except MalformedTrajectory:
        for column in per_field:  # a long cut payload: what was read is freed in chunks too
            empty_in_chunks(column, 8 * LOOP_CHUNK_POINTS, pause)
        raise
    fields = []
    for column in per_field:
        lengths = {len(values) for values in column}
        # A field with one length for every point becomes one array, as on the fast path.
        if len(lengths) == 1:
            fields.append(_stack(column, lengths.pop(), pause))
            empty_in_chunks(column, 8 * LOOP_CHUNK_POINTS, pause)
        else:
            fields.append(column)
    times_ns = np.array(times, dtype=np.int64)
    empty_in_chunks(times, CHUNK_POINTS, pause)
    return (times_ns, *fields)


def empty_in_chunks(values: list, chunk: int, pause: Callable[[], None] | None) -> None:
    """Empty a long list `chunk` items at a time, calling `pause` in between. Freeing a list
    frees its items in one C call that holds the GIL: ≈10 ms for 31,000 small numpy arrays,
    ≈3 ms for 300,000 ints."""
    if pause is None:
        return
    while values:
        pause()
        del values[-chunk:]


def _stack(column: list[np.ndarray], length: int, pause: Callable[[], None] | None) -> np.ndarray:
    """(M, length) array of M (length,) arrays, by np.concatenate (np.array of a list of arrays
    takes ≈5 µs per array, holding the GIL throughout), in chunks with `pause` in between."""
    stacked = np.empty((len(column), length))
    if length == 0:
        return stacked
    step = len(column) if pause is None else 8 * LOOP_CHUNK_POINTS
    for start in range(0, len(column), step):
        if pause is not None:
            pause()
        chunk = column[start:start + step]
        np.concatenate(chunk, out=stacked[start:start + len(chunk)].reshape(-1))
    return stacked


def sampled_trajectory(decoded: DecodedTrajectory, selector: JointSelector,
                       pause: Callable[[], None] | None = None) -> SampledTrajectory:
    """Check and convert a decoded trajectory for the controlled joints, with the checks of
    `core.inputs.checked_reference` (the controller's, the same reason keys and messages).
    `selector` is the caller's JointSelector (its cache is not thread-safe: one per thread).
    `pause`, if given, is called between chunks of building SampledTrajectory's bisect list,
    which is one long GIL hold otherwise (≈13 ms for 300,000 points here).
    """
    times, positions, velocities, accelerations = checked_reference(
        decoded.joint_names, selector, decoded.times_ns, decoded.positions, decoded.velocities,
        decoded.accelerations)
    if pause is None or len(times) <= CHUNK_POINTS:
        return SampledTrajectory(times, positions, velocities, accelerations)
    bisect_times: list[int] = []
    for start in range(0, len(times), CHUNK_POINTS):
        pause()
        bisect_times.extend(times[start:start + CHUNK_POINTS].tolist())
    return SampledTrajectory(times, positions, velocities, accelerations, times_list=bisect_times)


def trajectory_from_payload(payload: bytes, selector: JointSelector,
                            pause: Callable[[], None] | None = None) -> tuple[SampledTrajectory, DecodedTrajectory]:
    """decode_trajectory + sampled_trajectory: (trajectory, decoded message). Raises
    MalformedTrajectory or InputRejected."""
    decoded = decode_trajectory(payload, pause)
    return sampled_trajectory(decoded, selector, pause), decoded


def serialize_trajectory(joint_names: Sequence[str], times_ns, positions, velocities=None, accelerations=None,
                         effort=None, stamp_ns: int = 0, frame_id: str = "", big_endian: bool = False) -> bytes:
    """The plain-CDR JointTrajectory whose points all have the same lengths, built with numpy.

    times_ns: (M,) time_from_start [ns] (int32 seconds); positions, velocities, accelerations,
    effort: (M, L) each, None for none. What rclpy deserializes to the same message (tests and
    benchmarks make 300,000-point payloads with it in 20 ms; rclpy takes ≈4 s to build and
    serialize them).
    """
    times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
    count = len(times)
    arrays = [np.zeros((count, 0)) if values is None else np.asarray(values, dtype=float).reshape(count, -1)
              for values in (positions, velocities, accelerations, effort)]
    lengths = [values.shape[1] for values in arrays]
    seconds, nanoseconds = np.divmod(times, 1_000_000_000)
    stamp_sec, stamp_nanosec = divmod(int(stamp_ns), 1_000_000_000)
    order = ">" if big_endian else "<"
    out = bytearray(b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00")

    def put(fmt: str, *values) -> None:
        out.extend(bytes(-(len(out) - 4) % struct.calcsize(fmt.lstrip("0123456789")[0])))  # align to the first item
        out.extend(struct.pack(order + fmt, *values))

    def put_string(text: str) -> None:
        data = text.encode() + b"\0"
        put("I", len(data))
        out.extend(data)

    put("iI", stamp_sec, stamp_nanosec)
    put_string(frame_id)
    put("I", len(joint_names))
    for name in joint_names:
        put_string(name)
    put("I", count)
    if count == 0:
        return bytes(out)
    for values in arrays:  # point 0 (its layout may differ from the others': see the docstring)
        put("I", len(values[0]))
        if len(values[0]):
            put(f"{len(values[0])}d", *values[0].tolist())
    put("iI", int(seconds[0]), int(nanoseconds[0]))
    out.extend(bytes(-(len(out) - 4) % 4))
    layout = _point_layout(len(out) - 4, lengths)
    names, formats, offsets = ["sec", "nanosec"], [order + "i4", order + "u4"], [layout.duration_offset,
                                                                                 layout.duration_offset + 4]
    for index, length in enumerate(lengths):
        names.append(f"count{index}"), formats.append(order + "u4"), offsets.append(layout.count_offsets[index])
        if length:
            names.append(f"data{index}"), formats.append((order + "f8", (length,)))
            offsets.append(layout.data_offsets[index])
    points = np.zeros(count - 1, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                                 "itemsize": layout.size}))
    points["sec"], points["nanosec"] = seconds[1:], nanoseconds[1:]
    for index, (length, values) in enumerate(zip(lengths, arrays)):
        points[f"count{index}"] = length
        if length:
            points[f"data{index}"] = values[1:]
    out.extend(points.tobytes())
    return bytes(out)
