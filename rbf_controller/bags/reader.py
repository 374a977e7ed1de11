"""Read what the controller recorded from MCAP bags, offline and without ROS (no rclpy); or
rebuild the same trial from a robot's own topics (`read_raw_trial`).

A "bag" is whatever a user has on disk:

- a rosbag2 bag folder with `metadata.yaml`: its files are read in the order of
  `relative_file_paths` (what `ros2 bag record -s mcap` writes, split or not);
- a folder of split `.mcap` files without `metadata.yaml` (what a killed recorder leaves): the
  files are read in the order of their `_<index>` suffix, compared as numbers (`_2` before `_10`);
- a single `.mcap` file (a `metadata.yaml` path stands for its folder).

Chunks may be compressed with zstd or lz4, or not at all. Message payloads may be compressed one
by one (`ros2 bag record --compression-mode message`: each payload one whole zstd or lz4 frame):
metadata.yaml's `compression_mode: MESSAGE` and `compression_format` say so, and without that a
payload starting with the zstd (28 b5 2f fd) or lz4 frame magic (04 22 4d 18) is decompressed,
which a plain CDR payload (00 00 or 00 01) cannot be mistaken for. A "not plain CDR" error names
compression as a possible cause.

A file its writer never closed (a recorder killed by SIGKILL, a crash or a power cut: no
data-end record, no footer, maybe a partial last record) is read up to its last complete record
and reported in `BagOrigin.unclosed_files` (`UnclosedFile`: messages read, the log
time of the last, the bytes of a partial record after it). What the writer had not yet written
is in no file and cannot be counted: our recorder writes, at open, an MCAP Metadata record
`rbf_controller.recorder` with its `flush_interval` [s] (it writes a chunk at least that often)
and `chunk_size` [bytes], so at most flush_interval seconds of messages before the end are lost;
without that record (`ros2 bag record`) the bound is unknown, up to one chunk.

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

Raw robot topics (`read_raw_trial`: sensor_msgs/JointState, trajectory_msgs/JointTrajectory,
std_msgs/Float64MultiArray commands) are decoded by hand for the same reason and in the same
way: JointStates with `joint_state_cdr.JointStateDecoder` for the first message of each layout
and numpy gathers for the rest, commands like the controller state, the few references with
`trajectory_cdr.decode_trajectory`, the controller's own decoder (mcap_ros2 turns the 31,000
points of a 62 s reference into Python objects in 0.35 s, longer than reading the rest of the bag). The reference is sampled with the
controller's own `core.inputs.SampledTrajectory`. A 62 s, 500 Hz three-topic bag (62,001
messages) reads in 0.13 s, about 460,000 messages/s (0.18 s with zstd per message).

Errors are `BagError` with a one-line message that names the bag, so a command can print it as is.

Damaged and hostile files. Whatever a file holds, reading it ends with valid results or a
BagError, in time about linear in the bytes that are read and memory bounded by the caps here;
test_bag_fuzz.py feeds mutated real bags to the reader to hold it to that. The checks are
written by hand because nothing under the reader makes them: PyYAML expands aliases and its
errors span lines; Python's `open` blocks on a FIFO and reads /dev/zero forever; the mcap
library allocates whatever a record length says; the codecs allocate what a frame header says.

- Only regular files are opened: the path is stat'ed first (a FIFO, device, socket or directory
  where a file belongs is refused by name), opened non-blocking and checked again by fstat.
- metadata.yaml: at most METADATA_MAX_BYTES (4 MiB; rosbag2 writes a few KiB), UTF-8, parsed by
  the safe loader (libyaml's, which caps nesting) with anchors and aliases refused before
  anything is built (a "billion laughs" file cannot expand), every field used checked for its
  type; YAML errors in one line with their line and column.
- Every record length is checked against the end of the file (or of its chunk) before anything
  is read, and records that are read into memory against MAX_CHUNK_BYTES (1 GiB): a chunk's
  declared uncompressed size must be within that cap and within what its compressed bytes can
  expand to (zstd 32768:1, lz4 256:1) before a buffer is allocated, the frame's own content size
  must agree, and the result must have the declared size. Payloads compressed per message are
  checked the same way. Schema, channel and metadata records are read up to 1 MiB (their leading
  fields are what is used).
- A file that ends with a footer was finished: a record that runs past its end is damage, not a
  cut. Opcode 0x00 is in no MCAP record: zero-filled data is refused at its first byte, whatever
  the size of the file (a sparse 10 GiB file is refused at once). Records that hold no message
  (indexes, attachments, unknown opcodes, which the spec lets readers skip) are skipped up to
  MAX_SKIPPED_RECORDS plus one per known channel after each chunk, then refused.
- Left as is: a chunk within the cap is decompressed whole, so a 32 KB file holding a zstd chunk
  of 1 GiB of zero records takes 1 GiB and about 3 s before it is refused; the chunks' CRCs are
  not checked (a damaged payload decodes to other values or is refused by the CDR decoders).
"""

from __future__ import annotations

import math
import os
import re
import stat
import struct
from array import array
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import MappingProxyType
from typing import BinaryIO

import numpy as np
import yaml

from rbf_controller.core import metrics
from rbf_controller.core.inputs import InputRejected, JointSelector, SampledTrajectory, trajectory_from_points
from rbf_controller.wire.trajectory_cdr import DecodedTrajectory, MalformedTrajectory
from rbf_controller.wire.trajectory_cdr import decode_trajectory as decode_joint_trajectory
from rbf_controller.wire.joint_state_cdr import JointStateDecoder, MalformedJointState
from rbf_controller.wire.multiarray_cdr import ArrayDimension, CdrLayout, MalformedMultiArray, parse_cdr_layout
from rbf_controller.core.state_layout import MAX_SAMPLES_PER_MESSAGE, SAMPLE_DIMENSION, STAMP_FIELD
from rbf_controller.core.trace import Trace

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
CONTROLLER_STATE_TYPE = "std_msgs/msg/Float64MultiArray"  # also the type of the PWM commands
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"

# Record opcodes of the MCAP spec used here.
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
_OP_METADATA = 0x0C
# The fewest bytes each record's fixed fields take (MCAP spec); a shorter record is damage.
_MIN_RECORD_LENGTH = {_OP_FOOTER: 20, _OP_SCHEMA: 2 + 4 + 4 + 4, _OP_CHANNEL: 2 + 2 + 4 + 4 + 4, _OP_MESSAGE: 22,
                      _OP_CHUNK: 8 + 8 + 8 + 4 + 4 + 8, _OP_METADATA: 4 + 4, _OP_DATA_END: 4}
_FOOTER_LENGTH = 8 + 8 + 4  # summary start, summary offset start, summary crc

# Bounds on what a file can make the reader allocate or do (see "Damaged and hostile files").
METADATA_MAX_BYTES = 4 * 2**20  # [bytes] a metadata.yaml (rosbag2's are a few KiB)
MAX_LISTED_FILES = 100_000  # files a metadata.yaml may list
MAX_CHUNK_BYTES = 2**30  # [bytes] a chunk's records, compressed or not, and a message
_MAX_CHUNK_HEADER = 8 + 8 + 8 + 4 + 4 + 2**16 + 8  # [bytes] a chunk's fields before its records
# Records that hold no message, schema or channel (indexes, attachments, metadata, unknown
# opcodes) a file may have: this many, plus one per known channel after each chunk (its message
# indexes). Unknown opcodes are skipped, as the spec allows, up to this bound.
MAX_SKIPPED_RECORDS = 65_536
_DEFINITION_READ = 2**20  # [bytes] read of a schema, channel or metadata record (its leading fields)
# The most bytes one compressed byte can become: zstd's RLE block (4 bytes -> 128 KiB), lz4's
# 255-byte match-length steps; plus a frame's worth of slack [bytes].
_MAX_EXPANSION = {"zstd": 2**17 // 4, "lz4": 256}
_EXPANSION_SLACK = 2**17
# The MCAP Metadata record where our recorder (bag_writer.LOSS_BOUND_METADATA) writes its
# flush_interval [s] and chunk_size [bytes]: what a killed recorder can have lost.
LOSS_BOUND_METADATA = "rbf_controller.recorder"
_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
# libyaml's parser when PyYAML has it (fast; nesting capped at 1000 levels), else PyYAML's own.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
# Message record body: channel_id u16, sequence u32, log_time u64, publish_time u64, then data.
_MESSAGE_HEADER_SIZE = 2 + 4 + 8 + 8
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U16_U16 = struct.Struct("<HH")
# Messages outside chunks (an unchunked file) are decoded in batches of this many.
_LOOSE_BATCH = 8192
_SPLIT_INDEX = re.compile(r"^(?P<stem>.*)_(?P<index>\d+)$")


def printable(text: str) -> str:
    """`text` with every character that is not printable escaped (\\n, \\x1b, \\u2028, ...).

    Messages quote what files hold (topic names, layout labels, joint names): a label with a
    newline would break the one-line promise, and an escape sequence could drive the terminal.
    """
    if text.isprintable():
        return text
    return "".join(character if character.isprintable() else repr(character)[1:-1] for character in text)


class BagError(Exception):
    """A bag that cannot be read as asked; the message is one line and names the bag
    (anything unprintable it quotes from the files is escaped, see `printable`)."""

    def __init__(self, message: str, *args: object) -> None:
        super().__init__(printable(str(message)), *args)


class NothingReadable(BagError):
    """A bag whose files were all cut short before a single complete message (a crash at start)."""


class MissingTopic(BagError):
    """A bag without a topic that was asked for, or with no message on it.

    topic         the topic asked for
    found_topics  {topic: type} of what the bag has
    """

    def __init__(self, topic: str, found_topics: Mapping[str, str], message: str) -> None:
        super().__init__(message)
        self.topic = topic
        self.found_topics = dict(found_topics)


# --------------------------------------------------------------------------------------------
# Which files make up a bag


def _split_sort_key(file: Path) -> tuple[str, int, str]:
    """Order split files `<stem>_<k>.mcap` by stem, then by k as a number."""
    match = _SPLIT_INDEX.match(file.stem)
    if match is None:
        return (file.stem, -1, file.name)
    return (match["stem"], int(match["index"]), file.name)


def _file_kind(mode: int) -> str:
    """What a non-regular file is, in words, from its st_mode."""
    for test, kind in _FILE_KINDS:
        if test(mode):
            return kind
    return "not a regular file"


def _stat(path: Path) -> os.stat_result | None:
    """os.stat of `path` (symlinks followed), None if there is nothing there."""
    try:
        return os.stat(path)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as error:  # ValueError: a NUL byte in the path
        raise BagError(f"{path}: cannot read: {getattr(error, 'strerror', None) or error}") from None


def _open_regular(path: Path) -> BinaryIO:
    """Open `path` for reading, only if it is a regular file.

    Anything else is refused before it is read: a FIFO (open would block until a writer
    comes), a device (/dev/zero never ends), a socket, a directory. The path is stat'ed first
    for a clear reason, opened non-blocking (a FIFO swapped in after the stat cannot block),
    and the opened descriptor is checked again.
    """
    status = _stat(path)
    if status is None:
        raise BagError(f"{path}: no such file")
    if not stat.S_ISREG(status.st_mode):
        raise BagError(f"{path}: {_file_kind(status.st_mode)}, not a regular file")
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as error:
        raise BagError(f"{path}: cannot read: {error.strerror or error}") from None
    try:
        mode = os.fstat(descriptor).st_mode
        if not stat.S_ISREG(mode):
            raise BagError(f"{path}: {_file_kind(mode)}, not a regular file")
        os.set_blocking(descriptor, True)
        return os.fdopen(descriptor, "rb")
    except BaseException:
        os.close(descriptor)
        raise


@dataclass(frozen=True)
class _BagLayout:
    """The files of a bag, in recording order, and how its message payloads are compressed.

    message_compression  "zstd" or "lz4" when metadata.yaml says `compression_mode: MESSAGE`
                         (every payload is one compressed frame); "" otherwise, when payloads
                         are recognised by their frame magic instead (see `_MessageInflater`)
    """

    files: list[Path]
    message_compression: str = ""


def _yaml_type(value: object) -> str:
    """The YAML name of a parsed value's type, for "is a list, not a string" messages."""
    names = {dict: "a mapping", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
             float: "a number", type(None): "empty", bytes: "binary data"}
    return names.get(type(value), f"a {type(value).__name__}")


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _yaml_problem(error: yaml.YAMLError) -> str:
    """A YAML error in one line, with its line and column (PyYAML's own text spans several)."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None)
    if mark is None or problem is None:
        return _one_line(error)
    context = getattr(error, "context", None)
    return f"line {mark.line + 1}, column {mark.column + 1}: {_one_line(problem)}" + (
        f" ({_one_line(context)})" if context else "")


def load_metadata(metadata_path: str | Path) -> object:
    """Parse a rosbag2 metadata.yaml, refusing what no rosbag2 writes and what would not be
    bounded: a file over METADATA_MAX_BYTES, text that is not UTF-8, YAML anchors or aliases
    (a "billion laughs" file of a few hundred bytes expands to gigabytes when its values are
    walked). Returns the parsed document, of whatever type it is; raises BagError (one line,
    YAML errors with their line and column).
    """
    path = Path(metadata_path)
    with _open_regular(path) as stream:
        raw = stream.read(METADATA_MAX_BYTES + 1)
    if len(raw) > METADATA_MAX_BYTES:
        raise BagError(f"{path}: larger than {METADATA_MAX_BYTES // 2**20} MiB, not a rosbag2 metadata file "
                       f"(those are a few KiB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise BagError(f"{path}: not UTF-8 text (byte 0x{raw[error.start]:02x} at offset {error.start}), "
                       f"not a rosbag2 metadata file") from None
    try:
        # An anchor or alias needs a literal & or *, so text without either needs no event pass.
        if "&" in text or "*" in text:
            for event in yaml.parse(text, Loader=_YAML_LOADER):
                if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                    mark = event.start_mark
                    raise BagError(f"{path}: line {mark.line + 1}, column {mark.column + 1}: YAML anchors and "
                                   f"aliases are refused (rosbag2 writes none, and they can expand a small "
                                   f"file to gigabytes)")
        return yaml.load(text, Loader=_YAML_LOADER)
    except BagError:
        raise
    except yaml.YAMLError as error:
        raise BagError(f"{path}: not valid YAML: {_yaml_problem(error)}") from None
    except Exception as error:  # the constructors' own errors: int('9' * 5000), bad !!binary, ...
        raise BagError(f"{path}: not a rosbag2 metadata file ({type(error).__name__}: "
                       f"{_one_line(error)[:200]})") from None


def _text_field(info: Mapping, name: str, metadata_path: Path) -> str:
    """A string field of the metadata ("" when absent or empty); BagError if of another type."""
    value = info.get(name)
    if value is None:
        return ""
    if not isinstance(value, str):
        raise BagError(f"{metadata_path}: {name} is {_yaml_type(value)}, not a string")
    return value


def _listed_files(info: Mapping, metadata_path: Path) -> list[str]:
    relative_paths = info.get("relative_file_paths")
    if relative_paths is None:
        return []
    if not isinstance(relative_paths, list):
        raise BagError(f"{metadata_path}: relative_file_paths is {_yaml_type(relative_paths)}, not a list")
    if len(relative_paths) > MAX_LISTED_FILES:
        raise BagError(f"{metadata_path}: relative_file_paths lists {len(relative_paths)} files; "
                       f"readable: up to {MAX_LISTED_FILES}")
    for index, relative in enumerate(relative_paths):
        if not isinstance(relative, str):
            raise BagError(f"{metadata_path}: relative_file_paths[{index}] is {_yaml_type(relative)}, not a string")
        if not relative or "\0" in relative:
            raise BagError(f"{metadata_path}: relative_file_paths[{index}] is {relative[:200]!r}, not a file name")
    seen: set[str] = set()
    for relative in relative_paths:
        if relative in seen:  # it would be read again, in full, each time
            raise BagError(f"{metadata_path}: relative_file_paths lists {relative[:200]!r} more than once")
        seen.add(relative)
    return relative_paths


def _files_from_metadata(folder: Path, metadata_path: Path) -> _BagLayout:
    document = load_metadata(metadata_path)
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        found = "no" if not isinstance(document, dict) or info is None else _yaml_type(info)
        raise BagError(f"{metadata_path}: not a rosbag2 metadata file ({found} rosbag2_bagfile_information "
                       f"mapping; the document is {_yaml_type(document)})")
    storage = _text_field(info, "storage_identifier", metadata_path) or "mcap"
    if storage != "mcap":
        raise BagError(
            f"{folder}: the bag is stored as {storage[:100]!r}, not MCAP; record with "
            f"`ros2 bag record -s mcap` or convert it with `ros2 bag convert`"
        )
    mode = _text_field(info, "compression_mode", metadata_path).upper()
    compression_format = _text_field(info, "compression_format", metadata_path)
    if mode == "FILE":
        raise BagError(
            f"{folder}: the bag's files are compressed as whole files "
            f"({compression_format[:100]}); decompress it with `ros2 bag decompress` first"
        )
    message_compression = ""
    if mode == "MESSAGE":
        message_compression = compression_format.lower()
        if message_compression not in _MESSAGE_CODECS:
            raise BagError(
                f"{folder}: metadata.yaml says every message is compressed with "
                f"{compression_format[:100]!r}; readable: {', '.join(_MESSAGE_CODECS)} "
                f"(or decompress it with `ros2 bag decompress`)"
            )
    files = []
    for relative in _listed_files(info, metadata_path):
        # Old rosbag2 versions wrote paths relative to the bag folder's parent.
        found = None
        for candidate in (folder / relative, folder / Path(relative).name):
            status = _stat(candidate)
            if status is None:
                continue
            if not stat.S_ISREG(status.st_mode):
                raise BagError(f"{folder}: metadata.yaml lists {relative[:200]!r}, which is "
                               f"{_file_kind(status.st_mode)}, not a file")
            found = candidate
            break
        if found is None:
            raise BagError(f"{folder}: metadata.yaml lists {relative[:200]!r}, which is not in the folder")
        files.append(found)
    return _BagLayout(files, message_compression)


def _bag_layout(path: str | Path) -> _BagLayout:
    bag = Path(path)
    status = _stat(bag)
    if status is None:
        raise BagError(f"{bag}: no such file or folder")
    if stat.S_ISREG(status.st_mode):
        if bag.name != "metadata.yaml":
            return _BagLayout([bag])
        folder = bag.parent
    elif stat.S_ISDIR(status.st_mode):
        if bag.name == "metadata.yaml":
            raise BagError(f"{bag}: a directory, not a rosbag2 metadata file")
        folder = bag
    else:
        raise BagError(f"{bag}: {_file_kind(status.st_mode)}, not a bag file or folder")
    metadata_path = folder / "metadata.yaml"
    layout = _files_from_metadata(folder, metadata_path) if _stat(metadata_path) is not None else _BagLayout([])
    if not layout.files:
        files = []
        for file in folder.glob("*.mcap"):
            file_status = _stat(file)
            if file_status is None:  # a dangling symlink
                continue
            if not stat.S_ISREG(file_status.st_mode):
                raise BagError(f"{file}: {_file_kind(file_status.st_mode)}, where an MCAP file is expected")
            files.append(file)
        layout = _BagLayout(sorted(files, key=_split_sort_key), layout.message_compression)
    if not layout.files:
        other = sorted(f.name for f in folder.iterdir() if f.suffix in (".db3", ".zstd"))
        hint = f" (found {', '.join(other)}: not MCAP storage)" if other else ""
        raise BagError(f"{folder}: no .mcap files in this folder{hint}")
    return layout


def bag_files(path: str | Path) -> list[Path]:
    """Return the MCAP files of the bag at `path`, in recording order.

    path  a rosbag2 bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml

    Raises BagError if the path does not exist or holds no MCAP file.
    """
    return _bag_layout(path).files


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
        raise BagError(f"not a plain-CDR Float64MultiArray: {error}{_not_cdr_hint(payload[:2])}") from None
    data = np.frombuffer(payload, dtype=layout.float_dtype, count=layout.count, offset=layout.data_start)
    return Float64MultiArray(layout.dims, layout.data_offset, data.astype(np.float64))


# --------------------------------------------------------------------------------------------
# Walking the records of an MCAP file


@dataclass
class _ChannelInfo:
    topic: str
    schema_name: str
    message_encoding: str


# Called with (buffer, payload starts (M,) int64, payload sizes (M,) int64, log times (M,) int64
# [ns], file) for the messages of one wanted topic found in one chunk, or in one batch of
# unchunked messages. Payloads compressed per message arrive decompressed.
_BatchSink = Callable[[bytes, np.ndarray, np.ndarray, np.ndarray, Path], None]


@dataclass(frozen=True)
class UnclosedFile:
    """An MCAP file its writer never closed (no data-end record, no footer): a recorder killed
    (SIGKILL, a crash, a power cut) while writing. What it holds was read; what the writer had
    not yet written is lost, and no count of it exists anywhere.

    path              the file
    size              its size [bytes]
    messages          complete message records read from it, of every topic
    first_log_time_ns log time of its first message record [ns], None without messages
    last_log_time_ns  log time of its last complete message record [ns], None without messages
    partial_bytes     bytes after its last complete record (a record the writer had begun) [bytes]
    flush_interval_s  the writer's flush interval [s] from its `rbf_controller.recorder`
                      metadata record (at most this much before the end can be lost); None
                      when the file has no such record (e.g. `ros2 bag record`)
    chunk_size_bytes  the writer's chunk size [bytes] from the same record, None when unknown
    """

    path: Path
    size: int
    messages: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    partial_bytes: int
    flush_interval_s: float | None = None
    chunk_size_bytes: int | None = None

    def describe(self) -> str:
        """One line for the user: what was read, what was dropped, and what can have been lost."""
        if self.last_log_time_ns is None:
            kept = "no complete message"
        else:
            span = (self.last_log_time_ns - (self.first_log_time_ns or 0)) * 1e-9
            kept = (f"{self.messages} complete messages, the last logged {span:.3f} s after the file's first "
                    f"(log time {self.last_log_time_ns * 1e-9:.6f} s)")
        partial = (f"{self.partial_bytes} bytes of a partial record after it were dropped"
                   if self.partial_bytes else "it ends after a complete record")
        if self.flush_interval_s is not None:
            bound = (f"at most {self.flush_interval_s:g} s of messages before the end may be lost (the "
                     f"recorder's flush_interval)")
        else:
            chunk = f", {self.chunk_size_bytes} bytes" if self.chunk_size_bytes else ""
            bound = (f"how much is unknown: up to one chunk{chunk} (no {LOSS_BOUND_METADATA} metadata "
                     f"states a flush interval)")
        return (f"{self.path} was not closed (recorder killed?): read {kept}; {partial}; messages the "
                f"writer had not yet written are lost and cannot be counted: {bound}")


@dataclass
class _FileScan:
    """What one pass over an MCAP file found."""

    channels: dict[int, _ChannelInfo] = field(default_factory=dict)
    schemas: dict[int, str] = field(default_factory=dict)
    message_count: int = 0
    wanted_message_counts: dict[str, int] = field(default_factory=dict)  # per wanted topic
    closed: bool = False  # the pass reached the data-end record or the footer
    partial_bytes: int = 0  # bytes after the last complete record of a file not closed
    size: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    loss_bound: dict[str, str] = field(default_factory=dict)  # the rbf_controller.recorder metadata

    def topics(self) -> dict[str, str]:
        return {info.topic: info.schema_name for info in self.channels.values()}

    def unclosed(self, file: Path) -> UnclosedFile:
        """The file as an UnclosedFile (call only when not `closed`)."""
        flush_interval = _positive_number(self.loss_bound.get("flush_interval"), float)
        chunk_size = _positive_number(self.loss_bound.get("chunk_size"), int)
        return UnclosedFile(file, self.size, self.message_count, self.first_log_time_ns, self.last_log_time_ns,
                            self.partial_bytes, flush_interval, chunk_size)


def _positive_number(text: str | None, kind: type) -> float | int | None:
    """`text` as a finite number > 0 of `kind`, None if absent or not one (a damaged record)."""
    try:
        value = kind(text)
    except (TypeError, ValueError, OverflowError):
        return None
    return value if math.isfinite(value) and value > 0 else None


def _read_magic(file: Path, stream) -> None:
    head = stream.read(len(MCAP_MAGIC))
    if head == MCAP_MAGIC:
        return
    if not head:
        what = "it is empty"
    elif len(head) < len(MCAP_MAGIC):
        what = f"it has only {len(head)} bytes"
    elif not any(head):
        what = "it starts with zero bytes: never written, or zero-filled"
    else:
        what = f"it starts with {head!r}, not the MCAP magic"
    hint = {
        ".db3": "; a sqlite3 rosbag2 file? record with `ros2 bag record -s mcap`",
        ".zstd": "; a file-compressed bag? decompress it with `ros2 bag decompress`",
    }.get(file.suffix, "")
    raise BagError(f"{file}: not an MCAP file ({what}{hint})")


def _ends_with_footer(stream, size: int) -> bool:
    """Whether the file ends with a footer record and the closing magic: a finished file."""
    tail_size = 9 + _FOOTER_LENGTH + len(MCAP_MAGIC)
    if size < len(MCAP_MAGIC) + tail_size:
        return False
    stream.seek(size - tail_size)
    tail = stream.read(tail_size)
    return tail[-len(MCAP_MAGIC):] == MCAP_MAGIC and _RECORD_HEAD.unpack_from(tail) == (_OP_FOOTER, _FOOTER_LENGTH)


def _expansion_bound(compression: str, compressed_size: int) -> int:
    """The most bytes `compressed_size` bytes of zstd or lz4 can decompress to [bytes]."""
    return _MAX_EXPANSION[compression] * compressed_size + _EXPANSION_SLACK


def _decompress(compression: str, compressed: bytes, uncompressed_size: int, file: Path) -> bytes:
    """The records of a chunk, decompressed. The size the chunk declares is checked against
    MAX_CHUNK_BYTES and against what its compressed bytes can expand to before any buffer is
    allocated, the frame's own content size must agree with it, and the result must have it."""
    if uncompressed_size > MAX_CHUNK_BYTES:
        raise BagError(f"{file}: corrupt chunk: declares {uncompressed_size} bytes uncompressed; readable: "
                       f"up to {MAX_CHUNK_BYTES // 2**20} MiB per chunk")
    if compression in _MAX_EXPANSION and uncompressed_size > _expansion_bound(compression, len(compressed)):
        raise BagError(f"{file}: corrupt chunk: declares {uncompressed_size} bytes uncompressed from "
                       f"{len(compressed)} {compression} bytes, more than {compression} can expand to")
    try:
        if compression == "":
            data = compressed
        elif compression == "zstd":
            if zstandard is None:
                raise BagError(f"{file}: zstd-compressed chunks need the `zstandard` package")
            content_size = zstandard.frame_content_size(compressed)
            if content_size >= 0 and content_size != uncompressed_size:
                raise BagError(f"{file}: corrupt chunk: its zstd frame holds {content_size} bytes, the chunk "
                               f"declares {uncompressed_size}")
            # max_output_size bounds a frame that states no content size
            data = zstandard.decompress(compressed, uncompressed_size)
        elif compression == "lz4":
            if lz4_frame is None:
                raise BagError(f"{file}: lz4-compressed chunks need the `lz4` package")
            content_size = lz4_frame.get_frame_info(compressed)["content_size"]
            if content_size and content_size != uncompressed_size:
                raise BagError(f"{file}: corrupt chunk: its lz4 frame holds {content_size} bytes, the chunk "
                               f"declares {uncompressed_size}")
            if content_size:
                data = lz4_frame.decompress(compressed)
            else:  # no content size in the frame: stop at the declared size
                decompressor = lz4_frame.LZ4FrameDecompressor()
                data = decompressor.decompress(compressed, max_length=uncompressed_size + 1)
        else:
            raise BagError(f"{file}: unknown chunk compression {compression[:100]!r}")
    except BagError:
        raise
    except Exception as error:  # the codecs raise their own error types on corrupt input
        raise BagError(f"{file}: corrupt {compression} chunk: {_one_line(error)}") from None
    if len(data) != uncompressed_size:
        raise BagError(
            f"{file}: corrupt chunk: {len(data)} bytes after decompression, {uncompressed_size} announced"
        )
    return data


# Per-message compression (`ros2 bag record --compression-mode message`): each payload is one
# whole zstd or lz4 frame. The frame magics, read as little-endian uint32 from the first 4 bytes,
# cannot start a plain CDR payload, whose first two bytes are 00 00 or 00 01.
_ZSTD_FRAME_MAGIC = 0xFD2FB528  # bytes 28 b5 2f fd
_LZ4_FRAME_MAGIC = 0x184D2204  # bytes 04 22 4d 18
_MESSAGE_CODECS = {"zstd": _ZSTD_FRAME_MAGIC, "lz4": _LZ4_FRAME_MAGIC}
_CODEC_OF_MAGIC = {magic: name for name, magic in _MESSAGE_CODECS.items()}
_COMPRESSION_HINT = ("; a bag recorded with `--compression-mode message` has compressed payloads: "
                     "zstd and lz4 frames are read, other formats are not")
_INFLATE_PIECE = 1 << 20  # [bytes] read at a time from a frame that states no content size


def _not_cdr_hint(payload_head: bytes | memoryview) -> str:
    """The compression hint for a payload that does not start like plain CDR, else ""."""
    head = bytes(payload_head[:2])
    return "" if head in (b"\x00\x00", b"\x00\x01") else _COMPRESSION_HINT


class _MessageInflater:
    """Decompresses the payloads of a batch that are compressed per message.

    `compression` comes from metadata.yaml ("zstd" or "lz4": every payload is a frame of that
    format) or is "" (no metadata, or metadata without message compression): then a payload is
    decompressed when it starts with the zstd or lz4 frame magic, and passed on as is otherwise.
    As for chunks, a frame's stated content size is checked (against what its bytes can expand
    to, and what a batch may hold: MAX_CHUNK_BYTES) before it is decompressed.
    """

    def __init__(self, compression: str, file: Path) -> None:
        self.compression = compression
        self.file = file
        self._zstd = zstandard.ZstdDecompressor() if zstandard is not None else None

    def _bounded_read(self, reader, limit: int) -> bytes:
        """All of a decompressing reader, refusing more than `limit` bytes (frames that state no size)."""
        pieces, total = [], 0
        while True:
            piece = reader.read(_INFLATE_PIECE)
            if not piece:
                return b"".join(pieces)
            total += len(piece)
            if total > limit:
                raise BagError(f"{self.file}: a compressed message expands to more than {limit} bytes")
            pieces.append(piece)

    def _inflate(self, codec: str, payload: bytes, topic: str, budget: int) -> bytes:
        limit = min(budget, _expansion_bound(codec, len(payload)))
        try:
            if codec == "zstd":
                if self._zstd is None:
                    raise BagError(f"{self.file}: {topic}: zstd-compressed messages need the `zstandard` package")
                content_size = zstandard.frame_content_size(payload)
                if content_size > limit:
                    raise BagError(f"{self.file}: {topic}: a compressed message states {content_size} bytes of "
                                   f"content; readable: {limit}")
                if content_size >= 0:
                    return self._zstd.decompress(payload)
                # a frame written without its content size (not what rosbag2 writes)
                return self._bounded_read(self._zstd.stream_reader(payload), limit)
            if lz4_frame is None:
                raise BagError(f"{self.file}: {topic}: lz4-compressed messages need the `lz4` package")
            content_size = lz4_frame.get_frame_info(payload)["content_size"]
            if content_size > limit:
                raise BagError(f"{self.file}: {topic}: a compressed message states {content_size} bytes of "
                               f"content; readable: {limit}")
            if content_size:
                return lz4_frame.decompress(payload)
            decompressor = lz4_frame.LZ4FrameDecompressor()
            data = decompressor.decompress(payload, max_length=limit + 1)
            if len(data) > limit:
                raise BagError(f"{self.file}: {topic}: a compressed message expands to more than {limit} bytes")
            return data
        except BagError:
            raise
        except Exception as error:  # the codecs raise their own error types on corrupt input
            raise BagError(f"{self.file}: {topic}: a message does not decompress as {codec} "
                           f"({_one_line(error)}); is the bag compressed per message with another format?") from None

    def __call__(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, topic: str
                 ) -> tuple[bytes, np.ndarray, np.ndarray]:
        """(buffer, starts, sizes) with every compressed payload replaced by its content."""
        if self.compression:
            codecs = [self.compression] * starts.size
        else:
            raw = np.frombuffer(buffer, dtype=np.uint8)
            long_enough = starts[sizes >= 4]
            heads = raw[long_enough[:, None] + np.arange(4)].view("<u4").ravel()
            framed = np.isin(heads, list(_CODEC_OF_MAGIC))
            if not framed.any():
                return buffer, starts, sizes  # the usual case: plain CDR, nothing to copy
            codec_of = dict(zip(long_enough[framed].tolist(), (_CODEC_OF_MAGIC[h] for h in heads[framed].tolist())))
            codecs = [codec_of.get(start) for start in starts.tolist()]
        pieces = []
        budget = MAX_CHUNK_BYTES  # [bytes] for the whole batch, as for one chunk
        for start, size, codec in zip(starts.tolist(), sizes.tolist(), codecs):
            payload = buffer[start : start + size]
            piece = payload if codec is None else self._inflate(codec, payload, topic, budget)
            budget -= len(piece)
            if budget < 0:
                raise BagError(f"{self.file}: {topic}: the messages of one chunk expand to more than "
                               f"{MAX_CHUNK_BYTES // 2**20} MiB")
            pieces.append(piece)
        new_sizes = np.fromiter((len(piece) for piece in pieces), dtype=np.int64, count=len(pieces))
        new_starts = np.concatenate(([0], np.cumsum(new_sizes)[:-1])).astype(np.int64)
        return b"".join(pieces), new_starts, new_sizes


def _prefixed_string(buffer: bytes, position: int, end: int) -> tuple[str, int]:
    """The u32-length-prefixed UTF-8 string at `position`, which must end by `end`; and where it ends."""
    (size,) = _U32.unpack_from(buffer, position)
    start = position + 4
    if start + size > end:
        raise struct.error("a string runs past the end of its record")
    return buffer[start : start + size].decode("utf-8", "replace"), start + size


def _string_map(buffer: bytes, position: int, end: int) -> dict[str, str]:
    """The MCAP map<string, string> at `position` (u32 byte length, then key and value strings)."""
    (size,) = _U32.unpack_from(buffer, position)
    position += 4
    map_end = position + size
    if map_end > end:
        raise struct.error("a map runs past the end of its record")
    pairs = {}
    while position < map_end:
        key, position = _prefixed_string(buffer, position, map_end)
        pairs[key], position = _prefixed_string(buffer, position, map_end)
    return pairs


def _log_times(buffer: bytes, starts: np.ndarray) -> np.ndarray:
    """(M,) int64 log times [ns] of the message records whose payloads start at `starts`."""
    # The record body is channel u16, sequence u32, log_time u64, publish_time u64, payload.
    offsets = starts - (_MESSAGE_HEADER_SIZE - 6)
    raw = np.frombuffer(buffer, dtype=np.uint8)
    return raw[offsets[:, None] + np.arange(8)].view("<u8").ravel().astype(np.int64)


def _first_message_body(data: bytes) -> int:
    """Where the body of the first message record of a chunk's records starts (it has one)."""
    position = 0
    while True:
        opcode, length = _RECORD_HEAD.unpack_from(data, position)
        if opcode == _OP_MESSAGE:
            return position + 9
        position += 9 + length


def _corrupt(file: Path, where: int, what: str) -> BagError:
    return BagError(f"{file}: corrupt MCAP file: {what} (record at byte {where})")


class _Scanner:
    """One linear pass over an MCAP file, handing each wanted topic's payloads to its sink.

    The records (spec: https://mcap.dev/spec) are walked here with struct rather than with the
    mcap library's readers: those build a Python object per message and per message-index entry,
    which is what makes them slow (about 90,000 messages/s before any decoding). The pass skips
    index records, stops at DataEnd so the summary is never parsed, and needs no footer, so a
    file whose recorder was killed is read up to the cut. Every length is checked before it is
    used (see the module's "Damaged and hostile files").

    sinks                {topic: sink}; the topics wanted (none: only channels are listed)
    check_channel        called with (file, channel) for each channel of a wanted topic
    message_compression  the bag's per-message compression ("" to recognise frames by magic)
    """

    def __init__(
        self,
        file: Path,
        sinks: Mapping[str, _BatchSink] | None = None,
        check_channel: Callable[[Path, _ChannelInfo], None] | None = None,
        message_compression: str = "",
    ) -> None:
        self.file = file
        self.sinks = dict(sinks or {})
        self.check_channel = check_channel
        self.inflate = _MessageInflater(message_compression, file)
        self.scan = _FileScan(wanted_message_counts={topic: 0 for topic in self.sinks})
        self.wanted_topics: dict[int, str] = {}  # channel id -> wanted topic
        # unchunked messages waiting for a batch: per topic (payloads, log times [ns])
        self.loose: dict[str, tuple[list[bytes], list[int]]] = {topic: ([], []) for topic in self.sinks}
        self.loose_count = 0
        self.chunks = 0
        self.skipped_records = 0  # records that carry no message, schema or channel

    def _skip_record(self, opcode: int, where: int) -> None:
        """Count a record the pass does not use; refuse zero-filled data and floods of them."""
        if opcode == 0:
            raise _corrupt(self.file, where, "opcode 0x00, which no MCAP record has (zero-filled data?)")
        self.skipped_records += 1
        # A file holds a few such records, plus a message index per channel after each chunk.
        if self.skipped_records > MAX_SKIPPED_RECORDS + (len(self.scan.channels) + 1) * self.chunks:
            raise _corrupt(self.file, where, f"{self.skipped_records} records that hold no message "
                                             f"(unknown opcodes or indexes) for {self.chunks} chunk(s)")

    def _add_channel(self, record: bytes, body: int, end: int) -> None:
        # Channel: id u16, schema_id u16, topic string, message_encoding string, metadata map.
        channel_id, schema_id = _U16_U16.unpack_from(record, body)
        topic, after = _prefixed_string(record, body + 4, end)
        encoding, _ = _prefixed_string(record, after, end)
        schema_name = self.scan.schemas.get(schema_id, "") if schema_id else ""
        info = _ChannelInfo(topic, schema_name, encoding)
        self.scan.channels[channel_id] = info
        if topic in self.sinks:
            if self.check_channel is not None:
                self.check_channel(self.file, info)
            self.wanted_topics[channel_id] = topic

    def _add_schema(self, record: bytes, body: int, end: int) -> None:
        # Schema: id u16, name string, encoding string, data bytes.
        (schema_id,) = _U16.unpack_from(record, body)
        self.scan.schemas[schema_id], _ = _prefixed_string(record, body + 2, end)

    def _add_metadata(self, record: bytes) -> None:
        # Metadata: name string, metadata map<string, string>. Only the recorder's is kept.
        name, after = _prefixed_string(record, 0, len(record))
        if name == LOSS_BOUND_METADATA:
            self.scan.loss_bound = _string_map(record, after, len(record))

    def _deliver(self, topic: str, buffer: bytes, starts: np.ndarray, sizes: np.ndarray,
                 log_times: np.ndarray) -> None:
        self.scan.wanted_message_counts[topic] += starts.size
        buffer, starts, sizes = self.inflate(buffer, starts, sizes, topic)
        self.sinks[topic](buffer, starts, sizes, log_times, self.file)

    def _note_log_times(self, first: int, last: int) -> None:
        if self.scan.first_log_time_ns is None:
            self.scan.first_log_time_ns = first
        self.scan.last_log_time_ns = last

    def _scan_chunk(self, record: bytes, where: int) -> None:
        # Chunk: start u64, end u64, uncompressed_size u64, uncompressed_crc u32,
        # compression string, records length u64, records.
        (uncompressed_size,) = struct.unpack_from("<Q", record, 16)
        compression, after = _prefixed_string(record, 28, len(record))
        (records_size,) = struct.unpack_from("<Q", record, after)
        if after + 8 + records_size != len(record):
            raise _corrupt(self.file, where, f"a chunk declares {records_size} bytes of records in "
                                             f"{len(record) - after - 8}")
        compressed = record[after + 8 :]
        data = _decompress(compression, compressed, uncompressed_size, self.file)
        record_head, u16 = _RECORD_HEAD.unpack_from, _U16.unpack_from
        # per wanted topic, the body offsets of its message records in this chunk
        found: dict[str, array] = {topic: array("q") for topic in self.sinks}
        wanted = {channel: found[topic].append for channel, topic in self.wanted_topics.items()}
        lookup = wanted.get
        messages = 0
        last_body = -1
        position, end = 0, len(data)
        while position + 9 <= end:
            opcode, length = record_head(data, position)
            body = position + 9
            position = body + length
            if position > end:
                raise BagError(f"{self.file}: corrupt chunk: a record runs past the chunk's end")
            if opcode == _OP_MESSAGE:
                messages += 1
                last_body = body
                if wanted:
                    append = lookup(u16(data, body)[0])
                    if append is not None:
                        append(body)
            elif opcode == _OP_CHANNEL:
                self._add_channel(data, body, position)
                wanted = {channel: found[topic].append for channel, topic in self.wanted_topics.items()}
                lookup = wanted.get
            elif opcode == _OP_SCHEMA:
                self._add_schema(data, body, position)
            else:
                self._skip_record(opcode, where)
        if position != end:
            raise BagError(f"{self.file}: corrupt chunk: {end - position} bytes after its last record")
        self.scan.message_count += messages
        if not messages:  # no writer makes these: counted with the records that hold no message
            self._skip_record(_OP_CHUNK, where)
            return
        self.chunks += 1
        first_body = _first_message_body(data) if self.scan.first_log_time_ns is None else last_body
        self._note_log_times(self._chunk_log_time(data, first_body), self._chunk_log_time(data, last_body))
        raw = np.frombuffer(data, dtype=np.uint8)
        for topic, bodies in found.items():
            if bodies:
                bodies = np.frombuffer(bodies, dtype=np.int64)
                lengths = raw[bodies[:, None] - 8 + np.arange(8)].view("<u8").ravel()
                if (lengths < _MESSAGE_HEADER_SIZE).any():
                    raise BagError(f"{self.file}: corrupt chunk: a message record of "
                                   f"{int(lengths.min())} bytes, shorter than its header")
                starts = bodies + _MESSAGE_HEADER_SIZE
                sizes = lengths.astype(np.int64) - _MESSAGE_HEADER_SIZE
                self._deliver(topic, data, starts, sizes, _log_times(data, starts))

    def _chunk_log_time(self, data: bytes, body: int) -> int:
        """The log time [ns] of the message record whose body starts at `body` in a chunk."""
        (length,) = struct.unpack_from("<Q", data, body - 8)
        if length < _MESSAGE_HEADER_SIZE:
            raise BagError(f"{self.file}: corrupt chunk: a message record of {length} bytes, shorter than its header")
        return struct.unpack_from("<Q", data, body + 6)[0]

    def _add_loose_message(self, record: bytes) -> None:
        self.scan.message_count += 1
        log_time = struct.unpack_from("<Q", record, 6)[0]
        self._note_log_times(log_time, log_time)
        topic = self.wanted_topics.get(_U16.unpack_from(record, 0)[0])
        if topic is not None:
            payloads, log_times = self.loose[topic]
            payloads.append(record[_MESSAGE_HEADER_SIZE:])
            log_times.append(log_time)
            self.loose_count += 1
            if self.loose_count >= _LOOSE_BATCH:
                self._flush_loose()

    def _flush_loose(self) -> None:
        for topic, (payloads, log_times) in self.loose.items():
            if not payloads:
                continue
            sizes = np.array([len(payload) for payload in payloads], dtype=np.int64)
            starts = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
            buffer = b"".join(payloads)
            times = np.array(log_times, dtype=np.uint64).astype(np.int64)
            self.loose[topic] = ([], [])
            self._deliver(topic, buffer, starts, sizes, times)
        self.loose_count = 0

    def run(self) -> _FileScan:
        with _open_regular(self.file) as stream:
            _read_magic(self.file, stream)
            size = os.fstat(stream.fileno()).st_size
            self.scan.size = size
            finished = _ends_with_footer(stream, size)
            position = stream.seek(len(MCAP_MAGIC))
            try:
                self._walk(stream, position, size, finished)
            except struct.error as error:
                raise BagError(f"{self.file}: corrupt MCAP record ending near byte {stream.tell()}: {error}") from None
            self._flush_loose()
        return self.scan

    def _walk(self, stream, position: int, size: int, finished: bool) -> None:
        """Walk the data section from `position` to DataEnd, or to the end of a file not closed."""
        while True:
            head = stream.read(9)
            opcode, length = _RECORD_HEAD.unpack(head) if len(head) == 9 else (0, size)
            # Records that are read into memory have a bound, whatever the file's size.
            if opcode == _OP_CHUNK and length > MAX_CHUNK_BYTES + _MAX_CHUNK_HEADER:
                raise _corrupt(self.file, position, f"a chunk of {length} bytes; readable: up to "
                                                    f"{MAX_CHUNK_BYTES // 2**20} MiB")
            if opcode == _OP_MESSAGE and length > MAX_CHUNK_BYTES:
                raise _corrupt(self.file, position, f"a message of {length} bytes; readable: up to "
                                                    f"{MAX_CHUNK_BYTES // 2**20} MiB")
            # Every complete file has DataEnd before its summary and footer; a file that
            # stops first, or inside a record, is one whose writer stopped early. A file that
            # ends with a footer was finished: then a record that overruns it is damage.
            if position + 9 + length > size:
                if finished:
                    raise _corrupt(self.file, position, "a record runs past the end of the file, which has a footer")
                self.scan.partial_bytes = size - position
                return
            where = position
            position += 9 + length
            if length < _MIN_RECORD_LENGTH.get(opcode, 0):
                raise _corrupt(self.file, where, f"a record of opcode 0x{opcode:02x} with {length} bytes, "
                                                 f"fewer than its fields take")
            if opcode == _OP_CHUNK:
                self._scan_chunk(stream.read(length), where)
            elif opcode == _OP_MESSAGE:
                self._add_loose_message(stream.read(length))
            elif opcode in (_OP_DATA_END, _OP_FOOTER):
                self.scan.closed = True
                return
            elif opcode in (_OP_CHANNEL, _OP_SCHEMA, _OP_METADATA):
                # Only their leading fields are used: a long schema text or channel metadata map
                # is not read into memory.
                record = stream.read(min(length, _DEFINITION_READ))
                if opcode == _OP_CHANNEL:
                    self._add_channel(record, 0, len(record))
                elif opcode == _OP_SCHEMA:
                    self._add_schema(record, 0, len(record))
                else:
                    self._skip_record(opcode, where)
                    if length <= _DEFINITION_READ:
                        self._add_metadata(record)
                stream.seek(position)
            else:  # header, indexes, attachments, unknown opcodes: not needed here
                self._skip_record(opcode, where)
                stream.seek(position)


def _summary_topics(file: Path) -> dict[str, str] | None:
    """{topic: type} from the file's summary section; None when it has none or it is damaged.

    The summary is found through the footer and walked like the data section, each length
    checked against the summary's end (the mcap library's reader trusts them: a damaged
    length makes it allocate what it says).
    """
    with _open_regular(file) as stream:
        _read_magic(file, stream)
        size = os.fstat(stream.fileno()).st_size
        if not _ends_with_footer(stream, size):
            return None
        footer_start = size - len(MCAP_MAGIC) - 9 - _FOOTER_LENGTH
        stream.seek(footer_start + 9)
        (summary_start,) = struct.unpack("<Q", stream.read(8))
        if not len(MCAP_MAGIC) <= summary_start < footer_start or footer_start - summary_start > MAX_CHUNK_BYTES:
            return None
        stream.seek(summary_start)
        summary = stream.read(footer_start - summary_start)
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    position, end = 0, len(summary)
    try:
        while position + 9 <= end:
            opcode, length = _RECORD_HEAD.unpack_from(summary, position)
            body, position = position + 9, position + 9 + length
            if position > end or opcode == 0 or length < _MIN_RECORD_LENGTH.get(opcode, 0):
                return None
            if opcode == _OP_SCHEMA:
                (schema_id,) = _U16.unpack_from(summary, body)
                schemas[schema_id], _ = _prefixed_string(summary, body + 2, position)
            elif opcode == _OP_CHANNEL:
                channel_id, schema_id = _U16_U16.unpack_from(summary, body)
                channels[channel_id] = (_prefixed_string(summary, body + 4, position)[0], schema_id)
    except struct.error:
        return None
    if position != end:
        return None
    return {topic: schemas.get(schema_id, "") for topic, schema_id in channels.values()}


def _file_topics(file: Path) -> dict[str, str]:
    """Topics of one file from its summary section, or by a full pass if it has none."""
    found = _summary_topics(file)
    if not found:  # no footer (a file not closed), no summary or a damaged one: a full pass
        return _Scanner(file).run().topics()
    return found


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


@dataclass(frozen=True, eq=False)
class BagOrigin:
    """Where a bag trace came from and what the reader found on the way (`Trace.origin`).

    source            the bag as given
    topic             the topic read, e.g. "/controller_state" (raw trial: the JointState topic)
    joints            every joint in the messages, in the controller's order
    available_fields  every field name in the messages' layout (first layout seen); raw trial:
                      the fields rebuilt
    files             the MCAP files read, in order
    truncated_files   the files that were not closed (no data-end record: the recorder was
                      killed) and were read up to their last complete record
    lost_bytes        per such file: (bytes of a partial record after its last complete one,
                      file size); what the writer had not yet written is not in it
    unclosed_files    per such file: an UnclosedFile, with what was read and the loss bound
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
    truncated_files: tuple[Path, ...] = ()
    lost_bytes: Mapping[Path, tuple[int, int]] = field(default_factory=lambda: MappingProxyType({}))
    unclosed_files: Mapping[Path, UnclosedFile] = field(default_factory=lambda: MappingProxyType({}))
    raw_topics: RawTopics | None = None
    stamp_origin_ns: int | None = None
    notes: tuple[str, ...] = ()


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

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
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
                hint = _not_cdr_hint(buffer[int(starts[first]) : int(starts[first]) + 2])
                raise BagError(f"{self.source}: {self.topic} in {file.name}: {error}{hint}") from None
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

    def trace(self, files: Sequence[Path], unclosed: Mapping[Path, UnclosedFile]) -> Trace:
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
        origin = BagOrigin(source=self.source, topic=self.topic, joints=self.joints,
                           available_fields=self.available_fields, files=tuple(files), **_unclosed_fields(unclosed))
        return Trace(arrays, joint=self.joint, origin=origin)


def _unclosed_fields(unclosed: Mapping[Path, UnclosedFile]) -> dict:
    """The BagOrigin fields that describe the files not closed by their writer."""
    return {
        "truncated_files": tuple(unclosed),
        "lost_bytes": MappingProxyType({path: (file.partial_bytes, file.size) for path, file in unclosed.items()}),
        "unclosed_files": MappingProxyType(dict(unclosed)),
    }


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

    Returns a Trace with one (N,) float64 array per kept field, sorted by stamp, `joint` set,
    label "" (the caller labels it) and a BagOrigin as `origin` (files read, truncation).

    Raises BagError: the path does not exist, a file is not MCAP or is damaged, the bag holds no
    messages, the topic is missing (the message lists the bag's topics) or has another type, the
    joint or a field is not in the layout (the message lists what is).
    """
    source = Path(path)
    topic = _absolute_topic(topic)
    wanted_fields = None if fields is None else list(fields)
    collector = _StateCollector(source, topic, joint, wanted_fields)
    check = partial(_check_types, source, {topic: CONTROLLER_STATE_TYPE})
    scans = _scan_bag(source, {topic: collector.add_batch}, check)
    scans.require(topic, "--topic")
    return collector.trace(scans.files, scans.unclosed)


@dataclass
class _BagScan:
    """What the passes over every file of a bag found."""

    source: Path
    files: list[Path]
    found_topics: dict[str, str]  # {topic: type}, in order of first appearance
    wanted_counts: dict[str, int]  # messages per wanted topic
    unclosed: dict[Path, UnclosedFile]  # the files not closed by their writer

    def require(self, topic: str, option: str) -> None:
        """Raise BagError naming `topic` (and the bag's topics) if it is missing or empty.

        option  the command-line option that names the topic, for the "did you mean" hint
        """
        found = self.found_topics
        if topic not in found:
            leaf = topic.rsplit("/", 1)[-1]
            similar = [name for name in found if name.rsplit("/", 1)[-1] == leaf]
            hint = f" (did you mean {option} {similar[0]}?)" if similar else ""
            raise MissingTopic(topic, found, f"{self.source}: no topic {topic} in the bag{hint}; "
                                             f"{_describe_topics(found)}")
        if self.wanted_counts.get(topic, 0) == 0:
            raise MissingTopic(topic, found, f"{self.source}: topic {topic} has no messages; "
                                             f"{_describe_topics(found)}")


def _scan_bag(source: Path, sinks: Mapping[str, _BatchSink], check_channel) -> _BagScan:
    """Run one `_Scanner` pass over each file of the bag at `source`, in recording order.

    Raises NothingReadable if every file was cut before its first message, BagError for an
    empty bag or a damaged file.
    """
    layout = _bag_layout(source)
    found_topics: dict[str, str] = {}
    wanted_counts = dict.fromkeys(sinks, 0)
    total_messages = 0
    unclosed: dict[Path, UnclosedFile] = {}
    for file in layout.files:
        scan = _Scanner(file, sinks, check_channel, layout.message_compression).run()
        for channel in scan.channels.values():
            found_topics.setdefault(channel.topic, channel.schema_name)
        total_messages += scan.message_count
        for topic, count in scan.wanted_message_counts.items():
            wanted_counts[topic] += count
        if not scan.closed:
            unclosed[file] = scan.unclosed(file)
    if total_messages == 0:
        if unclosed:
            raise NothingReadable(f"{source}: nothing readable: {len(unclosed)} of {len(layout.files)} file(s) "
                                  "end before their first complete message (was the recorder killed at start?)")
        raise BagError(f"{source}: empty bag: no messages in {len(layout.files)} file(s)")
    return _BagScan(source, layout.files, found_topics, wanted_counts, unclosed)


def _check_types(source: Path, expected: Mapping[str, str], file: Path, channel: _ChannelInfo) -> None:
    """Refuse a wanted channel that is not CDR or not of the type expected for its topic."""
    if channel.message_encoding != "cdr":
        raise BagError(f"{source}: {channel.topic} in {file.name} is encoded as {channel.message_encoding!r}, not cdr")
    # An empty schema name (a channel without schema) is given the benefit of the doubt.
    wanted_type = expected[channel.topic]
    if channel.schema_name and channel.schema_name != wanted_type:
        raise BagError(f"{source}: {channel.topic} has type {channel.schema_name}, expected {wanted_type}")


# --------------------------------------------------------------------------------------------
# Raw robot topics: JointState + JointTrajectory reference + Float64MultiArray PWM


class _JointStateCollector:
    """Keeps stamp, log time, position and velocity of one joint from each JointState.

    JointStateDecoder parses the first message of each layout. A driver sends the same names
    every time, so its messages differ only in the stamp and the float values: the messages of a
    batch with the first one's size and the same bytes everywhere else (names, lengths, padding)
    have its layout, and the joint's values are gathered from all of them at once with numpy.
    """

    def __init__(self, source: Path, topic: str, joint: str | None) -> None:
        self.source = source
        self.topic = topic
        self.joint = joint
        self.joints: tuple[str, ...] = ()
        self.decoder = JointStateDecoder()
        # per group of one layout: stamps [ns], log times [ns], position, velocity, arrival order
        self.blocks: list[tuple[np.ndarray, ...]] = []
        self.received = 0
        self.skipped = {"missing_joint": 0, "length_mismatch": 0}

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

    def add_batch(self, buffer: bytes, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                  file: Path) -> None:
        raw = np.frombuffer(buffer, dtype=np.uint8)
        pending = np.ones(starts.size, dtype=bool)
        lane = np.arange(8)
        while pending.any():
            waiting = np.flatnonzero(pending)
            start, size = int(starts[waiting[0]]), int(sizes[waiting[0]])
            payload = buffer[start : start + size]
            try:
                message = self.decoder.decode(payload)
            except MalformedJointState as error:
                raise BagError(f"{self.source}: {self.topic} in {file.name}: not a JointState: {error}"
                               f"{_not_cdr_hint(payload)}") from None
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
            index = self._joint_index(names)
            if index is None:
                self.skipped["missing_joint"] += matching.size
                continue
            if message.position.size != len(names):
                self.skipped["length_mismatch"] += matching.size
                continue
            order = "<" if payload[1] == 1 else ">"
            at = starts[matching, None]
            sec = raw[at + 4 + lane[:4]].view(order + "i4").ravel().astype(np.int64)
            nanosec = raw[at + 8 + lane[:4]].view(order + "u4").ravel().astype(np.int64)
            position = raw[at + offsets[0] + 8 * index + lane].view(order + "f8").ravel().astype(np.float64)
            if message.velocity.size == len(names):
                velocity = raw[at + offsets[1] + 8 * index + lane].view(order + "f8").ravel().astype(np.float64)
            else:  # a position-only driver sends no velocities
                velocity = np.full(matching.size, math.nan)
            self.blocks.append((sec * 1_000_000_000 + nanosec, log_times[matching], position, velocity,
                                self.received + matching))
        self.received += starts.size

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
                               f"{_not_cdr_hint(payload)}") from None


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
        # As _StateCollector: messages with the first one's size and byte-identical prefix have
        # its layout, so their values are gathered at once.
        raw = np.frombuffer(buffer, dtype=np.uint8)
        pending = np.ones(starts.size, dtype=bool)
        while pending.any():
            first = int(np.flatnonzero(pending)[0])
            try:
                layout = parse_cdr_layout(buffer, int(starts[first]), int(sizes[first]))
            except MalformedMultiArray as error:
                hint = _not_cdr_hint(buffer[int(starts[first]) : int(starts[first]) + 2])
                raise BagError(f"{self.source}: {self.topic} in {file.name}: {error}{hint}") from None
            waiting = np.flatnonzero(pending)
            candidates = waiting[sizes[waiting] == layout.payload_size]
            prefix = np.frombuffer(layout.prefix, dtype=np.uint8)
            matching = candidates[(raw[starts[candidates, None] + np.arange(prefix.size)] == prefix).all(axis=1)]
            offsets = layout.data_start + 8 * np.arange(layout.count)
            values = raw[starts[matching, None, None] + offsets[None, :, None] + np.arange(8)]
            values = values.view(layout.float_dtype).reshape(matching.size, layout.count).astype(np.float64)
            self.blocks.append((layout, log_times[matching], values, self.received + matching))
            pending[matching] = False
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


RAW_FIELDS = ("stamp", "reference", "reference_velocity", "position", "velocity", "error", "pwm")


def read_raw_trial(
    path: str | Path,
    *,
    state_topic: str,
    reference_topic: str,
    pwm_topic: str | None = None,
    joint: str | None = None,
    pwm_joints: Sequence[str] | None = None,
) -> Trace:
    """Rebuild one joint's trial from a robot's own topics, as the controller saw it.

    path             a bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml
    state_topic      sensor_msgs/msg/JointState topic, e.g. /qarm/joint_states
    reference_topic  trajectory_msgs/msg/JointTrajectory topic, e.g. /reference
    pwm_topic        std_msgs/msg/Float64MultiArray commands, one value per joint; None if not recorded
    joint            the joint to score; needed when the JointStates carry several
    pwm_joints       the joint of each command value, for commands whose layout does not name them

    Returns a Trace with RAW_FIELDS (pwm only with pwm_topic), one sample per JointState, sorted
    by stamp, and a BagOrigin as `origin`; stamp [s] counts from the first sample
    (`origin.stamp_origin_ns`):

    - stamp: the JointState header stamp, exact in integer ns until the first is subtracted (a
      bag whose states are all unstamped is timed by log time). A repeated stamp is dropped (the
      controller makes no new step for it), as are states without the joint or with arrays of
      mismatched length (the controller refuses them).
    - reference: sampled as the controller samples it, with `core.inputs.SampledTrajectory`.
      A reference applies to the states logged at or after it, until the next one; states logged
      before the first are dropped (nothing was tracked yet). A one-point trajectory is a
      setpoint. A longer one is sampled at τ = t − t0, t0 its header stamp or, when zero, the
      stamp of the first state it applies to; between points the last point at or before τ is
      held, past the end its position at rest. A reference the controller would refuse (no such
      joint, bad lengths, NaN, decreasing times) is skipped and the previous one kept.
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
    --joint is needed, the joint is not in the messages or no state follows a usable reference.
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
    sinks: dict[str, _BatchSink] = {topics.state: states.add_batch, topics.reference: references.add_batch}
    expected = {topics.state: JOINT_STATE_TYPE, topics.reference: JOINT_TRAJECTORY_TYPE}
    commands = None
    if topics.pwm:
        commands = _CommandCollector(source, topics.pwm)
        sinks[topics.pwm] = commands.add_batch
        expected[topics.pwm] = CONTROLLER_STATE_TYPE
    scans = _scan_bag(source, sinks, partial(_check_types, source, expected))
    scans.require(topics.state, "--state-topic")
    scans.require(topics.reference, "--reference-topic")
    if topics.pwm:
        scans.require(topics.pwm, "--pwm-topic")
    states.check_joint()
    return _raw_series(source, topics, scans, states, references, commands)


def _raw_series(source: Path, topics: RawTopics, scans: _BagScan, states: _JointStateCollector,
                references: _TrajectoryCollector, commands: _CommandCollector | None) -> Trace:
    notes: list[str] = []
    joint = states.joint
    stamps, log_times, position, velocity = states.arrays()
    if stamps.size == 0:
        if states.skipped["missing_joint"]:
            raise BagError(f"{source}: no joint {joint!r} in {topics.state}; its joints: {', '.join(states.joints)}")
        raise BagError(f"{source}: no usable JointState on {topics.state}: every one has fewer positions than names")
    if not stamps.any():
        stamps = log_times.copy()
        notes.append(f"{topics.state}: the JointStates are unstamped (zero): timed by log time")
    order = np.argsort(stamps, kind="stable")  # ties stay in arrival order
    stamps, log_times, position, velocity = stamps[order], log_times[order], position[order], velocity[order]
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
    reference_logs = np.array([log_time for log_time, _, _ in accepted], dtype=np.int64)
    which = np.searchsorted(reference_logs, log_times, side="right") - 1
    scored = np.flatnonzero(first_of_stamp & (which >= 0))
    if scored.size == 0:
        raise BagError(f"{source}: no JointState on {topics.state} is logged after the first reference on "
                       f"{topics.reference}; nothing was tracked")

    # The reference at each scored state, by the controller's own lookup. States are in stamp
    # order; a stable sort by reference keeps that order within each reference.
    by_reference = scored[np.argsort(which[scored], kind="stable")]
    groups = np.split(by_reference, np.flatnonzero(np.diff(which[by_reference])) + 1)
    reference = np.empty(stamps.size)
    reference_velocity = np.empty(stamps.size)
    for members in groups:
        _, start_ns, trajectory = accepted[int(which[members[0]])]
        t0 = start_ns or int(stamps[members[0]])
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
    if commands is not None:
        command_logs, command_values = commands.column(joint, topics.pwm_joints, notes)
        latest = np.searchsorted(command_logs, log_times[scored], side="right") - 1
        arrays["pwm"] = np.where(latest >= 0, command_values[np.maximum(latest, 0)], 0.0)
        # The first state always precedes the first command (computed from it): only more is news.
        if (latest < 0).sum() > 1:
            notes.append(f"{topics.pwm}: PWM 0 for the {int((latest < 0).sum())} state(s) before the first command")
    dropped = {
        "logged before the first reference": int(((which < 0) & first_of_stamp).sum()),
        "with a repeated stamp": int((~first_of_stamp).sum()),
        f"without joint {joint}": states.skipped["missing_joint"],
        "with fewer positions than names": states.skipped["length_mismatch"],
    }
    dropped_text = ", ".join(f"{count} {why}" for why, count in dropped.items() if count)
    if dropped_text:
        notes.insert(0, f"{topics.state}: scored {scored.size} JointStates; left out {dropped_text}")
    for column in arrays.values():
        column.setflags(write=False)
    origin = BagOrigin(source=source, topic=topics.state, joints=states.joints, available_fields=tuple(arrays),
                       files=tuple(scans.files), **_unclosed_fields(scans.unclosed), raw_topics=topics,
                       stamp_origin_ns=int(stamps[scored[0]]), notes=tuple(notes))
    return Trace(arrays, joint=joint, origin=origin)


__all__ = [
    "CONTROLLER_STATE_TOPIC",
    "CONTROLLER_STATE_TYPE",
    "JOINT_STATE_TYPE",
    "JOINT_TRAJECTORY_TYPE",
    "RAW_FIELDS",
    "ArrayDimension",
    "BagError",
    "BagOrigin",
    "DecodedTrajectory",
    "Float64MultiArray",
    "MissingTopic",
    "NothingReadable",
    "RawTopics",
    "UnclosedFile",
    "bag_files",
    "decode_float64_multiarray",
    "decode_joint_trajectory",
    "load_metadata",
    "printable",
    "read_controller_state",
    "read_raw_trial",
    "topics",
]
