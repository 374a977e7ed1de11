"""Parse the layout of a serialized std_msgs/msg/Float64MultiArray (plain CDR), without rclpy.

Shared by the bag reader, which gathers whole chunks of controller states at once, and the
plant and the QArm driver, which read one command per sample (`CommandValues`): they need the
byte offset of the data and the layout, not Python objects for every message.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArrayDimension:
    """std_msgs/msg/MultiArrayDimension: label, size and stride (in elements)."""

    label: str
    size: int
    stride: int


@dataclass(frozen=True)
class CdrLayout:
    """Where things are in one serialized Float64MultiArray message.

    prefix        the payload bytes before the first data element: encapsulation header, layout,
                  element count and alignment padding. Messages with the same prefix and length
                  have the same layout, so their data can be gathered in one numpy operation.
    data_start    offset of data[0] from the start of the payload [bytes]
    payload_size  size of the payload it was parsed from [bytes]
    """

    little_endian: bool
    dims: tuple[ArrayDimension, ...]
    data_offset: int
    count: int
    data_start: int
    payload_size: int
    prefix: bytes

    @property
    def float_dtype(self) -> np.dtype:
        return np.dtype("<f8" if self.little_endian else ">f8")


class MalformedMultiArray(ValueError):
    """A payload that is not a plain-CDR Float64MultiArray; turned into BagError by callers."""


def parse_cdr_layout(buffer: bytes | memoryview, start: int, size: int) -> CdrLayout:
    """Parse the layout of the Float64MultiArray payload buffer[start:start + size].

    Plain CDR (XCDR1, what ROS 2 middlewares write): a 4-byte encapsulation header (0x00 0x01
    little-endian, 0x00 0x00 big-endian, 2 option bytes), then the fields, each primitive aligned
    to its own size counted from the end of the header:
        uint32 dim count; per dim: uint32 label length incl. NUL, label bytes, uint32 size,
        uint32 stride; uint32 data_offset; uint32 element count; float64 elements (aligned to 8).
    """
    if size < 4:
        raise MalformedMultiArray(f"payload of {size} bytes is shorter than the 4-byte CDR header")
    kind = (buffer[start] << 8) | buffer[start + 1]
    if kind not in (0x0000, 0x0001):
        raise MalformedMultiArray(
            f"CDR encapsulation 0x{kind:04x} is not plain CDR (0x0000 big-endian, 0x0001 little-endian)"
        )
    little_endian = kind == 0x0001
    u32 = struct.Struct("<I" if little_endian else ">I").unpack_from
    origin, end = start + 4, start + size
    position = 0  # relative to origin: CDR alignment is counted from the end of the header

    def read_u32() -> int:
        nonlocal position
        position = (position + 3) & ~3
        if origin + position + 4 > end:
            raise MalformedMultiArray(f"payload of {size} bytes ends inside the layout")
        (value,) = u32(buffer, origin + position)
        position += 4
        return value

    dim_count = read_u32()
    if dim_count * 12 > end - origin:  # each dimension takes at least 12 bytes
        raise MalformedMultiArray(f"layout claims {dim_count} dimensions in a {size}-byte payload")
    dims = []
    for _ in range(dim_count):
        label_size = read_u32()
        if origin + position + label_size > end:
            raise MalformedMultiArray(f"payload of {size} bytes ends inside a dimension label")
        label = bytes(buffer[origin + position : origin + position + label_size])
        position += label_size
        dims.append(ArrayDimension(label.rstrip(b"\0").decode("utf-8", "replace"), read_u32(), read_u32()))
    data_offset = read_u32()
    count = read_u32()
    if count:
        position = (position + 7) & ~7
        if origin + position + 8 * count > end:
            raise MalformedMultiArray(f"payload of {size} bytes is too short for {count} float64 values")
    data_start = 4 + position
    return CdrLayout(
        little_endian=little_endian,
        dims=tuple(dims),
        data_offset=data_offset,
        count=count,
        data_start=data_start,
        payload_size=size,
        prefix=bytes(buffer[start : start + data_start]),
    )


_LITTLE_DOUBLE, _BIG_DOUBLE = struct.Struct("<d"), struct.Struct(">d")


class CommandValues:
    """The values of serialized Float64MultiArray commands, one message at a time; None for one
    that is not well-formed CDR. A command arrives every sample and differs from the previous one
    only in its values, so the layout is parsed once and reused while the messages keep it (same
    size, same bytes before the data); then each value is read at its offset."""

    def __init__(self) -> None:
        self._layout: CdrLayout | None = None

    def values(self, payload: bytes) -> list[float] | None:
        layout = self._layout
        if layout is None or len(payload) != layout.payload_size or not payload.startswith(layout.prefix):
            try:
                layout = parse_cdr_layout(payload, 0, len(payload))
            except MalformedMultiArray:
                return None
            self._layout = layout
        unpack = (_LITTLE_DOUBLE if layout.little_endian else _BIG_DOUBLE).unpack_from
        start = layout.data_start
        return [unpack(payload, start + 8 * i)[0] for i in range(layout.count)]
