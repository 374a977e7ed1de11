"""Decode a serialized sensor_msgs/msg/JointState (plain CDR, as the middleware delivers it).

Why by hand: the controller answers every JointState, and rclpy's conversion of the serialized
message into Python objects (a JointState, its Header and Time, a list of names, three arrays)
plus picking the joints out of them was a sixth of the controller's CPU per lock-step. Here the
three float64 sequences become numpy views of the payload, and the names are decoded only when
their bytes change (a driver sends the same names every time). No rclpy import.

Plain CDR (XCDR1): a 4-byte encapsulation header (0x00 0x01 little-endian, 0x00 0x00 big-endian,
2 option bytes), then the fields, each primitive aligned to its size counted from the end of the
header:
    int32 stamp.sec, uint32 stamp.nanosec, string frame_id,
    sequence<string> name, sequence<double> position, velocity, effort
where a string is uint32 length (with the NUL) + bytes, and a sequence is uint32 count +
elements (float64 aligned to 8).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np


class MalformedJointState(ValueError):
    """The payload is not a plain-CDR JointState; the message says where it breaks."""


class DecodedJointState(NamedTuple):
    """One JointState: stamp [ns], joint names, position [rad], velocity [rad/s], effort [N·m].

    The arrays are read-only float64 views of the payload; their lengths are as sent (they may
    differ from the number of names: validation is the caller's).
    """

    stamp_ns: int
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


_LITTLE = (struct.Struct("<iI"), struct.Struct("<I"), np.dtype("<f8"))
_BIG = (struct.Struct(">iI"), struct.Struct(">I"), np.dtype(">f8"))


class JointStateDecoder:
    """Decodes JointState payloads, remembering the last name block it decoded."""

    def __init__(self) -> None:
        # (byte order, start of the name sequence): the same bytes there decode to the same names
        self._name_key: tuple[int, int] | None = None
        self._name_block = b""
        self._names: tuple[str, ...] = ()
        # The layout of the last payload decoded whole: (its size, its header and its bytes from
        # the frame_id to the position count, the velocity and effort counts' (offset, bytes),
        # the three arrays' (count, offset), the names). A driver's next message differs only in
        # the stamp and the values: when the bytes that fix the layout are the same, so is the
        # rest. (The size does not fix the effort count: bytes after the last array are allowed.)
        self._layout: tuple | None = None

    def decode(self, payload: bytes) -> DecodedJointState:
        layout = self._layout
        if layout is not None and len(payload) == layout[0] and payload[:4] == layout[1][:4]:
            size, fixed, (velocity_at, velocity_count), (effort_at, effort_count), arrays, names = layout
            if (payload[12:12 + len(fixed) - 4] == fixed[4:] and payload[velocity_at:velocity_at + 4] == velocity_count
                    and payload[effort_at:effort_at + 4] == effort_count):
                stamp_struct, _, float_dtype = _LITTLE if payload[1] == 1 else _BIG
                sec, nanosec = stamp_struct.unpack_from(payload, 4)
                return DecodedJointState(sec * 1_000_000_000 + nanosec, names,
                                         *[np.frombuffer(payload, dtype=float_dtype, count=count, offset=offset)
                                           for count, offset in arrays])
        return self._decode_layout(payload)

    def _decode_layout(self, payload: bytes) -> DecodedJointState:
        size = len(payload)
        if size < 4 or payload[0] != 0 or payload[1] not in (0, 1):
            raise MalformedJointState(f"not plain CDR: header {payload[:4].hex() or 'missing'}")
        stamp_struct, u32_struct, float_dtype = _LITTLE if payload[1] == 1 else _BIG
        u32 = u32_struct.unpack_from
        end = size - 4  # positions below are relative to the end of the header

        def count_at(position: int) -> tuple[int, int]:
            """(uint32 at the next 4-aligned position, position after it)."""
            position = (position + 3) & ~3
            if position + 4 > end:
                raise MalformedJointState(f"payload of {size} bytes ends before a length field")
            return u32(payload, 4 + position)[0], position + 4

        if end < 8:
            raise MalformedJointState(f"payload of {size} bytes ends inside the stamp")
        sec, nanosec = stamp_struct.unpack_from(payload, 4)
        length, position = count_at(8)
        position += length  # frame_id, unused
        names_start = position
        cached = self._name_block
        if (self._name_key == (payload[1], names_start)
                and payload[4 + names_start:4 + names_start + len(cached)] == cached):
            position = names_start + len(cached)
            names = self._names
        else:
            count, position = count_at(position)
            if count > end:  # each name takes at least 4 bytes
                raise MalformedJointState(f"{count} names cannot fit in {size} bytes")
            decoded = []
            for _ in range(count):
                length, position = count_at(position)
                if length == 0 or position + length > end:
                    raise MalformedJointState(f"payload of {size} bytes ends inside a joint name")
                decoded.append(payload[4 + position:4 + position + length - 1].decode("utf-8", "replace"))
                position += length
            names = tuple(decoded)
            self._name_key, self._name_block, self._names = (
                (payload[1], names_start), payload[4 + names_start:4 + position], names)
        arrays, places, count_fields = [], [], []
        for field in ("position", "velocity", "effort"):
            count_field = (position + 3) & ~3
            count, position = count_at(position)
            if count:
                position = (position + 7) & ~7
                if position + 8 * count > end:
                    raise MalformedJointState(f"payload of {size} bytes is too short for {count} {field} values")
            arrays.append(np.frombuffer(payload, dtype=float_dtype, count=count, offset=4 + position))
            places.append((count, 4 + position))
            count_fields.append((4 + count_field, payload[4 + count_field:8 + count_field]))
            position += 8 * count
        # from the header to the position count, the stamp's 8 bytes left out
        fixed = payload[:4] + payload[12:count_fields[0][0] + 4]
        self._layout = (size, fixed, count_fields[1], count_fields[2], tuple(places), names)
        return DecodedJointState(sec * 1_000_000_000 + nanosec, names, *arrays)
