"""Read what the controller recorded from MCAP bags, offline and without ROS (no rclpy).

A "bag" is whatever a user has on disk:

- a rosbag2 bag folder with `metadata.yaml`: its files are read in the order of
  `relative_file_paths` (what `ros2 bag record -s mcap` writes, split or not);
- a folder of split `.mcap` files without `metadata.yaml` (what a killed recorder leaves): the
  files are read in the order of their `_<index>` suffix, compared as numbers (`_2` before `_10`);
- a single `.mcap` file (a `metadata.yaml` path stands for its folder).

Chunks may be compressed with zstd or lz4, or not at all. A file that ends early (a recorder that
was killed mid-write has no footer and may have a partial last record) is read up to the cut and
reported in `ControllerStateSeries.truncated_files`.

The controller state (`/controller_state`, std_msgs/msg/Float64MultiArray) has the layout of
`state_layout`: one control step per message, or B steps per message under an outer `sample`
dimension; fields are looked up by name, never by position, so fields can be added later.

Why the records and the CDR are decoded here by hand: the mcap readers and mcap_ros2's generic
decoder build Python objects per message and per index entry, about 20,000 decoded messages/s
together, while a 62 s trial at 500 Hz holds 31,000 state messages and the study has 12 bags.
The controller's messages all share one layout (same
labels, same sizes), so their serialized prefix is byte-identical: each chunk is checked against
the layout parsed from its first message and the wanted float64 columns are gathered from all of
its messages at once with numpy. Messages with another layout are parsed on their own.
Only the requested fields of the requested joint are kept, so memory grows with
N·(fields kept), not with the size of the messages.

Errors are `BagError` with a one-line message that names the bag, so a command can print it as is.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import MappingProxyType

import numpy as np
import yaml
from mcap.reader import make_reader

from .multiarray_cdr import ArrayDimension, CdrLayout, MalformedMultiArray, parse_cdr_layout
from .state_layout import MAX_SAMPLES_PER_MESSAGE, SAMPLE_DIMENSION, STAMP_FIELD

try:  # The same optional codecs the mcap library itself uses for chunk compression.
    import zstandard
except ImportError:  # pragma: no cover - both are installed by requirements.txt via mcap
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

MCAP_MAGIC = b"\x89MCAP0\r\n"
CONTROLLER_STATE_TOPIC = "/controller_state"
CONTROLLER_STATE_TYPE = "std_msgs/msg/Float64MultiArray"

# Record opcodes of the MCAP spec used here.
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
# Message record body: channel_id u16, sequence u32, log_time u64, publish_time u64, then data.
_MESSAGE_HEADER_SIZE = 2 + 4 + 8 + 8
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U16_U16 = struct.Struct("<HH")
# Messages outside chunks (an unchunked file) are decoded in batches of this many.
_LOOSE_BATCH = 8192
_SPLIT_INDEX = re.compile(r"^(?P<stem>.*)_(?P<index>\d+)$")


class BagError(Exception):
    """A bag that cannot be read as asked; the message is one line and names the bag."""


class NothingReadable(BagError):
    """A bag whose files were all cut short before a single complete message (a crash at start)."""


# --------------------------------------------------------------------------------------------
# Which files make up a bag


def _split_sort_key(file: Path) -> tuple[str, int, str]:
    """Order split files `<stem>_<k>.mcap` by stem, then by k as a number."""
    match = _SPLIT_INDEX.match(file.stem)
    if match is None:
        return (file.stem, -1, file.name)
    return (match["stem"], int(match["index"]), file.name)


def _files_from_metadata(folder: Path, metadata_path: Path) -> list[Path]:
    try:
        document = yaml.safe_load(metadata_path.read_text())
        info = document["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, TypeError, KeyError) as error:
        raise BagError(f"{metadata_path}: not a rosbag2 metadata file ({error})") from None
    storage = info.get("storage_identifier") or "mcap"
    if storage != "mcap":
        raise BagError(
            f"{folder}: the bag is stored as {storage!r}, not MCAP; record with "
            f"`ros2 bag record -s mcap` or convert it with `ros2 bag convert`"
        )
    if str(info.get("compression_mode") or "").upper() == "FILE":
        raise BagError(
            f"{folder}: the bag's files are compressed as whole files "
            f"({info.get('compression_format')}); decompress it with `ros2 bag decompress` first"
        )
    files = []
    for relative in info.get("relative_file_paths") or []:
        # Old rosbag2 versions wrote paths relative to the bag folder's parent.
        candidates = [folder / relative, folder / Path(relative).name]
        found = next((candidate for candidate in candidates if candidate.is_file()), None)
        if found is None:
            raise BagError(f"{folder}: metadata.yaml lists {relative!r}, which is not in the folder")
        files.append(found)
    return files


def bag_files(path: str | Path) -> list[Path]:
    """Return the MCAP files of the bag at `path`, in recording order.

    path  a rosbag2 bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml

    Raises BagError if the path does not exist or holds no MCAP file.
    """
    bag = Path(path)
    if not bag.exists():
        raise BagError(f"{bag}: no such file or folder")
    if bag.is_file() and bag.name != "metadata.yaml":
        return [bag]
    folder = bag.parent if bag.is_file() else bag
    metadata_path = folder / "metadata.yaml"
    files = _files_from_metadata(folder, metadata_path) if metadata_path.is_file() else []
    if not files:
        files = sorted((f for f in folder.glob("*.mcap") if f.is_file()), key=_split_sort_key)
    if not files:
        other = sorted(f.name for f in folder.iterdir() if f.suffix in (".db3", ".zstd"))
        hint = f" (found {', '.join(other)}: not MCAP storage)" if other else ""
        raise BagError(f"{folder}: no .mcap files in this folder{hint}")
    return files


# --------------------------------------------------------------------------------------------
# CDR decoding of std_msgs/msg/Float64MultiArray


@dataclass(frozen=True, eq=False)
class Float64MultiArray:
    """A decoded std_msgs/msg/Float64MultiArray.

    dims         the layout's dimensions, outermost first
    data_offset  layout.data_offset [elements]
    data         (count,) float64 values, native byte order
    """

    dims: tuple[ArrayDimension, ...]
    data_offset: int
    data: np.ndarray


def decode_float64_multiarray(payload: bytes | memoryview) -> Float64MultiArray:
    """Decode one CDR-serialized std_msgs/msg/Float64MultiArray (little- or big-endian).

    This is the per-message reference decoder; `read_controller_state` decodes whole chunks
    with the same layout parser. Raises BagError on a payload that is not one.
    """
    try:
        layout = parse_cdr_layout(payload, 0, len(payload))
    except MalformedMultiArray as error:
        raise BagError(f"not a plain-CDR Float64MultiArray: {error}") from None
    data = np.frombuffer(payload, dtype=layout.float_dtype, count=layout.count, offset=layout.data_start)
    return Float64MultiArray(layout.dims, layout.data_offset, data.astype(np.float64))


# --------------------------------------------------------------------------------------------
# Walking the records of an MCAP file


@dataclass
class _ChannelInfo:
    topic: str
    schema_name: str
    message_encoding: str


# Called with (buffer, payload starts (M,) int64, payload sizes (M,) int64, file) for the
# messages of the wanted topic found in one chunk, or in one batch of unchunked messages.
_BatchSink = Callable[[bytes, np.ndarray, np.ndarray, Path], None]


@dataclass
class _FileScan:
    """What one pass over an MCAP file found."""

    channels: dict[int, _ChannelInfo] = field(default_factory=dict)
    schemas: dict[int, str] = field(default_factory=dict)
    message_count: int = 0
    wanted_message_count: int = 0
    truncated: bool = False
    lost_bytes: int = 0  # bytes after the last complete record of a truncated file
    size: int = 0

    def topics(self) -> dict[str, str]:
        return {info.topic: info.schema_name for info in self.channels.values()}


def _read_magic(file: Path, stream) -> None:
    head = stream.read(len(MCAP_MAGIC))
    if head == MCAP_MAGIC:
        return
    if not head:
        what = "it is empty"
    elif len(head) < len(MCAP_MAGIC):
        what = f"it has only {len(head)} bytes"
    else:
        what = f"it starts with {head!r}, not the MCAP magic"
    hint = {
        ".db3": "; a sqlite3 rosbag2 file? record with `ros2 bag record -s mcap`",
        ".zstd": "; a file-compressed bag? decompress it with `ros2 bag decompress`",
    }.get(file.suffix, "")
    raise BagError(f"{file}: not an MCAP file ({what}{hint})")


def _decompress(compression: str, compressed: bytes, uncompressed_size: int, file: Path) -> bytes:
    try:
        if compression == "":
            data = compressed
        elif compression == "zstd":
            if zstandard is None:
                raise BagError(f"{file}: zstd-compressed chunks need the `zstandard` package")
            data = zstandard.decompress(compressed, uncompressed_size)
        elif compression == "lz4":
            if lz4_frame is None:
                raise BagError(f"{file}: lz4-compressed chunks need the `lz4` package")
            data = lz4_frame.decompress(compressed)
        else:
            raise BagError(f"{file}: unknown chunk compression {compression!r}")
    except BagError:
        raise
    except Exception as error:  # the codecs raise their own error types on corrupt input
        raise BagError(f"{file}: corrupt {compression} chunk: {error}") from None
    if len(data) != uncompressed_size:
        raise BagError(
            f"{file}: corrupt chunk: {len(data)} bytes after decompression, {uncompressed_size} announced"
        )
    return data


def _prefixed_string(buffer: bytes, position: int) -> tuple[str, int]:
    (size,) = _U32.unpack_from(buffer, position)
    start = position + 4
    if start + size > len(buffer):
        raise struct.error("string runs past the end of its record")
    return buffer[start : start + size].decode("utf-8", "replace"), start + size


class _Scanner:
    """One linear pass over an MCAP file, handing the wanted topic's payloads to a sink.

    The records (spec: https://mcap.dev/spec) are walked here with struct rather than with the
    mcap library's readers: those build a Python object per message and per message-index entry,
    which is what makes them slow (about 90,000 messages/s before any decoding). The pass skips
    index records, stops at DataEnd so the summary is never parsed, and needs no footer, so a
    file whose recorder was killed is read up to the cut.
    """

    def __init__(
        self,
        file: Path,
        wanted_topic: str | None,
        sink: _BatchSink | None,
        check_channel: Callable[[Path, _ChannelInfo], None] | None = None,
    ) -> None:
        self.file = file
        self.wanted_topic = wanted_topic
        self.sink = sink
        self.check_channel = check_channel
        self.scan = _FileScan()
        self.wanted_ids: set[int] = set()
        self.loose_payloads: list[bytes] = []

    def _add_channel(self, record: bytes, body: int) -> None:
        # Channel: id u16, schema_id u16, topic string, message_encoding string, metadata map.
        channel_id, schema_id = _U16_U16.unpack_from(record, body)
        topic, after = _prefixed_string(record, body + 4)
        encoding, _ = _prefixed_string(record, after)
        schema_name = self.scan.schemas.get(schema_id, "") if schema_id else ""
        info = _ChannelInfo(topic, schema_name, encoding)
        self.scan.channels[channel_id] = info
        if topic == self.wanted_topic:
            if self.check_channel is not None:
                self.check_channel(self.file, info)
            self.wanted_ids.add(channel_id)

    def _add_schema(self, record: bytes, body: int) -> None:
        # Schema: id u16, name string, encoding string, data bytes.
        (schema_id,) = _U16.unpack_from(record, body)
        self.scan.schemas[schema_id], _ = _prefixed_string(record, body + 2)

    def _scan_chunk(self, record: bytes) -> None:
        # Chunk: start u64, end u64, uncompressed_size u64, uncompressed_crc u32,
        # compression string, records length u64, records.
        (uncompressed_size,) = struct.unpack_from("<Q", record, 16)
        compression, after = _prefixed_string(record, 28)
        (records_size,) = struct.unpack_from("<Q", record, after)
        compressed = record[after + 8 : after + 8 + records_size]
        data = _decompress(compression, compressed, uncompressed_size, self.file)
        record_head, u16, wanted = _RECORD_HEAD.unpack_from, _U16.unpack_from, self.wanted_ids
        starts: list[int] = []
        sizes: list[int] = []
        messages = 0
        position, end = 0, len(data)
        while position + 9 <= end:
            opcode, length = record_head(data, position)
            body = position + 9
            position = body + length
            if position > end:
                raise BagError(f"{self.file}: corrupt chunk: a record runs past the chunk's end")
            if opcode == _OP_MESSAGE:
                messages += 1
                if wanted and u16(data, body)[0] in wanted:
                    starts.append(body + _MESSAGE_HEADER_SIZE)
                    sizes.append(length - _MESSAGE_HEADER_SIZE)
            elif opcode == _OP_CHANNEL:
                self._add_channel(data, body)
                wanted = self.wanted_ids
            elif opcode == _OP_SCHEMA:
                self._add_schema(data, body)
        self.scan.message_count += messages
        if starts:
            self.scan.wanted_message_count += len(starts)
            if self.sink is not None:
                self.sink(data, np.array(starts, dtype=np.int64), np.array(sizes, dtype=np.int64), self.file)

    def _add_loose_message(self, record: bytes) -> None:
        self.scan.message_count += 1
        if _U16.unpack_from(record, 0)[0] in self.wanted_ids:
            self.scan.wanted_message_count += 1
            self.loose_payloads.append(record[_MESSAGE_HEADER_SIZE:])
            if len(self.loose_payloads) >= _LOOSE_BATCH:
                self._flush_loose()

    def _flush_loose(self) -> None:
        if not self.loose_payloads:
            return
        sizes = np.array([len(payload) for payload in self.loose_payloads], dtype=np.int64)
        starts = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
        buffer = b"".join(self.loose_payloads)
        self.loose_payloads = []
        if self.sink is not None:
            self.sink(buffer, starts, sizes, self.file)

    def run(self) -> _FileScan:
        try:
            stream = open(self.file, "rb")
        except OSError as error:
            raise BagError(f"{self.file}: cannot read: {error.strerror or error}") from None
        with stream:
            _read_magic(self.file, stream)
            size = stream.seek(0, 2)
            self.scan.size = size
            position = stream.seek(len(MCAP_MAGIC))
            try:
                while True:
                    head = stream.read(9)
                    # Every complete file has DataEnd before its summary and footer; a file that
                    # stops first, or inside a record, is one whose writer stopped early.
                    if len(head) < 9:
                        self.scan.truncated, self.scan.lost_bytes = True, size - position
                        break
                    opcode, length = _RECORD_HEAD.unpack(head)
                    if position + 9 + length > size:
                        self.scan.truncated, self.scan.lost_bytes = True, size - position
                        break
                    position += 9 + length
                    if opcode == _OP_CHUNK:
                        self._scan_chunk(stream.read(length))
                    elif opcode == _OP_MESSAGE:
                        self._add_loose_message(stream.read(length))
                    elif opcode == _OP_CHANNEL:
                        self._add_channel(stream.read(length), 0)
                    elif opcode == _OP_SCHEMA:
                        self._add_schema(stream.read(length), 0)
                    elif opcode in (_OP_DATA_END, _OP_FOOTER):
                        break
                    else:  # header, indexes, attachments, metadata: not needed here
                        stream.seek(position)
            except struct.error as error:
                raise BagError(f"{self.file}: corrupt MCAP record ending near byte {position}: {error}") from None
            self._flush_loose()
        return self.scan


def _file_topics(file: Path) -> dict[str, str]:
    """Topics of one file from its summary section, or by a full pass if it has none."""
    try:
        with open(file, "rb") as stream:
            _read_magic(file, stream)
            stream.seek(0)
            summary = make_reader(stream).get_summary()
    except BagError:
        raise
    except OSError as error:
        raise BagError(f"{file}: cannot read: {error.strerror or error}") from None
    except Exception:  # no footer (truncated file) or damaged summary: fall back to a full pass
        summary = None
    if summary is None or not summary.channels:
        return _Scanner(file, None, None).run().topics()
    return {
        channel.topic: summary.schemas[channel.schema_id].name if channel.schema_id in summary.schemas else ""
        for channel in summary.channels.values()
    }


def topics(path: str | Path) -> dict[str, str]:
    """Return {topic: message type} of every topic in the bag at `path`, e.g.
    {"/controller_state": "std_msgs/msg/Float64MultiArray"}, in order of first appearance.

    Uses each file's summary section when it has one, else reads the file through.
    Raises BagError on a missing path or a file that is not MCAP.
    """
    found: dict[str, str] = {}
    for file in bag_files(path):
        for topic, type_name in _file_topics(file).items():
            found.setdefault(topic, type_name)
    return found


def _describe_topics(found: Mapping[str, str]) -> str:
    if not found:
        return "the bag has no topics"
    return "the bag has: " + ", ".join(f"{topic} ({type_name or 'no schema'})" for topic, type_name in found.items())


# --------------------------------------------------------------------------------------------
# The controller state


@dataclass(frozen=True, eq=False)
class ControllerStateSeries:
    """The controller state of one joint, as recorded in a bag, sorted by stamp.

    source            the bag as given
    topic             the topic read, e.g. "/controller_state"
    joint             the joint whose fields were kept
    joints            every joint in the messages, in the controller's order
    available_fields  every field name in the messages' layout (first layout seen)
    arrays            {field name: (N,) float64 array}, read-only, for the fields kept; units as
                      published: stamp [s], angles [rad], rates [rad/s], torque [N·m], pwm [-]
    files             the MCAP files read, in order
    truncated_files   the files that ended early and were read up to the cut
    lost_bytes        per truncated file: (bytes after its last complete record, file size)
    """

    source: Path
    topic: str
    joint: str
    joints: tuple[str, ...]
    available_fields: tuple[str, ...]
    arrays: Mapping[str, np.ndarray]
    files: tuple[Path, ...]
    truncated_files: tuple[Path, ...] = ()
    lost_bytes: Mapping[Path, tuple[int, int]] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise KeyError(
                f"field {name!r} was not read; read: {', '.join(self.arrays)} "
                f"(available: {', '.join(self.available_fields)})"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self.arrays

    def __len__(self) -> int:
        """Number of samples N."""
        return int(self.arrays[STAMP_FIELD].size)

    @property
    def fields(self) -> tuple[str, ...]:
        """The names of the fields kept."""
        return tuple(self.arrays)

    @property
    def stamp(self) -> np.ndarray:
        """(N,) controller clock at each step [s], increasing."""
        return self.arrays[STAMP_FIELD]


@dataclass(frozen=True)
class _StateColumns:
    """How to pull the kept fields of one joint out of messages with one CDR layout."""

    byte_offsets: np.ndarray  # (B·K,) offset of each kept field of each sample from the payload start [bytes]
    prefix: np.ndarray  # (P,) uint8, layout.prefix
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
        columns = _StateColumns(layout.data_start + 8 * indices, np.frombuffer(layout.prefix, np.uint8), samples)
        self.columns_by_layout[key] = columns
        return columns

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, file: Path) -> None:
        """Decode the messages buffer[starts[m]:starts[m] + sizes[m]], m < M, of one chunk."""
        raw = np.frombuffer(buffer, dtype=np.uint8)
        pending = np.ones(starts.size, dtype=bool)
        byte_lane = np.arange(8, dtype=np.int64)
        while True:
            waiting = np.flatnonzero(pending)
            if waiting.size == 0:
                break
            first = int(waiting[0])
            try:
                layout = parse_cdr_layout(buffer, int(starts[first]), int(sizes[first]))
            except MalformedMultiArray as error:
                raise BagError(f"{self.source}: {self.topic} in {file.name}: {error}") from None
            columns = self._columns_for(layout, file)
            # Same size and byte-identical prefix => same layout, same element positions.
            candidates = waiting[sizes[waiting] == layout.payload_size]
            prefix_bytes = raw[starts[candidates, None] + np.arange(columns.prefix.size)]
            matching = candidates[(prefix_bytes == columns.prefix).all(axis=1)]
            gathered = raw[starts[matching, None, None] + columns.byte_offsets[None, :, None] + byte_lane]
            samples = columns.samples
            values = gathered.view(layout.float_dtype).reshape(matching.size * samples, len(self.fields))
            self.blocks.append(values.astype(np.float64))
            # arrival order, then order within the message
            self.sequences.append(((self.received + matching)[:, None] * MAX_SAMPLES_PER_MESSAGE
                                   + np.arange(samples)).ravel())
            pending[matching] = False
        self.received += starts.size

    def series(self, files: Sequence[Path], truncated: Mapping[Path, tuple[int, int]]) -> ControllerStateSeries:
        assert self.fields is not None and self.joint is not None
        values = np.concatenate(self.blocks) if len(self.blocks) > 1 else self.blocks[0]
        stamps = values[:, 0]
        sequence = np.concatenate(self.sequences)
        if not (np.all(np.diff(sequence) > 0) and np.all(np.diff(stamps) >= 0)):
            order = np.lexsort((sequence, stamps))
            values = values[order]
        arrays = {}
        for k, name in enumerate(self.fields):
            column = np.ascontiguousarray(values[:, k])
            column.setflags(write=False)
            arrays[name] = column
        return ControllerStateSeries(
            source=self.source,
            topic=self.topic,
            joint=self.joint,
            joints=self.joints,
            available_fields=self.available_fields,
            arrays=MappingProxyType(arrays),
            files=tuple(files),
            truncated_files=tuple(truncated),
            lost_bytes=MappingProxyType(dict(truncated)),
        )


def _absolute_topic(topic: str) -> str:
    # Topic names in a bag are fully qualified; accept "controller_state" for "/controller_state".
    return topic if topic.startswith("/") else "/" + topic


def read_controller_state(
    path: str | Path,
    topic: str = CONTROLLER_STATE_TOPIC,
    joint: str | None = None,
    fields: Iterable[str] | None = None,
) -> ControllerStateSeries:
    """Read the controller state of one joint from the bag at `path`.

    path    a bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml
    topic   the controller-state topic (std_msgs/msg/Float64MultiArray), default /controller_state
    joint   the joint to keep, by name; default the first joint of the layout (the only one for
            a single-joint controller)
    fields  the field names to keep (stamp is always kept); default every field of the layout

    Returns a ControllerStateSeries with one (N,) float64 array per kept field, sorted by stamp.

    Raises BagError: the path does not exist, a file is not MCAP or is damaged, the bag holds no
    messages, the topic is missing (the message lists the bag's topics) or has another type, the
    joint or a field is not in the layout (the message lists what is).
    """
    source = Path(path)
    topic = _absolute_topic(topic)
    files = bag_files(source)
    wanted_fields = None if fields is None else list(fields)
    collector = _StateCollector(source, topic, joint, wanted_fields)
    found_topics: dict[str, str] = {}
    total_messages = wanted_messages = 0
    truncated: dict[Path, tuple[int, int]] = {}
    for file in files:
        scan = _Scanner(file, topic, collector.add_batch, partial(_check_state_channel, source)).run()
        for channel in scan.channels.values():
            found_topics.setdefault(channel.topic, channel.schema_name)
        total_messages += scan.message_count
        wanted_messages += scan.wanted_message_count
        if scan.truncated:
            truncated[file] = (scan.lost_bytes, scan.size)
    if total_messages == 0:
        if truncated:
            raise NothingReadable(f"{source}: nothing readable: {len(truncated)} of {len(files)} file(s) end "
                                  "before their first complete message (was the recorder killed at start?)")
        raise BagError(f"{source}: empty bag: no messages in {len(files)} file(s)")
    if topic not in found_topics:
        similar = [name for name in found_topics if name.rsplit("/", 1)[-1] == topic.rsplit("/", 1)[-1]]
        hint = f" (did you mean --topic {similar[0]}?)" if similar else ""
        raise BagError(f"{source}: no topic {topic} in the bag{hint}; {_describe_topics(found_topics)}")
    if wanted_messages == 0:
        raise BagError(f"{source}: topic {topic} has no messages; {_describe_topics(found_topics)}")
    return collector.series(files, truncated)


def _check_state_channel(source: Path, file: Path, channel: _ChannelInfo) -> None:
    if channel.message_encoding != "cdr":
        raise BagError(f"{source}: {channel.topic} in {file.name} is encoded as {channel.message_encoding!r}, not cdr")
    # An empty schema name (a channel without schema) is given the benefit of the doubt.
    if channel.schema_name and channel.schema_name != CONTROLLER_STATE_TYPE:
        raise BagError(
            f"{source}: {channel.topic} has type {channel.schema_name}, expected {CONTROLLER_STATE_TYPE}"
        )


__all__ = [
    "CONTROLLER_STATE_TOPIC",
    "CONTROLLER_STATE_TYPE",
    "ArrayDimension",
    "BagError",
    "ControllerStateSeries",
    "Float64MultiArray",
    "bag_files",
    "decode_float64_multiarray",
    "read_controller_state",
    "topics",
]
