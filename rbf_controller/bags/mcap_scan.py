"""One linear pass over the records of an MCAP file, by hand, handing payloads to sinks.

Why by hand: the mcap library's readers build a Python object per message and per
message-index entry, while a 62 s trial at 500 Hz holds 31,000 state messages and the study
has 12 bags. On the study's 12 bags (372,000 controller states, CPU time, best of 3;
`benchmarks/metrics_bags.py --libraries`) mcap's `iter_messages` yields about 95,000 messages/s
before any decoding and with mcap_ros2's decoder about 32,000/s; this pass with the reader's
numpy decoding reads about 530,000/s. Here the records are walked with struct; for each chunk
the payload offsets of every wanted topic are collected and handed over at once (a
`BatchSink`), so the decoders in `reader` gather the values of all of a chunk's messages with
numpy. The pass skips index records, stops at DataEnd so the summary is never parsed, and
needs no footer, so a file whose recorder was killed is read up to the cut.

A file its writer never closed (a recorder killed by SIGKILL, a crash or a power cut: no
data-end record, no footer, maybe a partial last record) is read up to its last complete record
and reported as an `UnclosedFile` (messages read, the log time of the last, the bytes of a
partial record after it). What the writer had not yet written is in no file and cannot be
counted: our recorder writes, at open, an MCAP Metadata record `LOSS_BOUND_METADATA` with its
`flush_interval` [s] (it writes a chunk at least that often) and `chunk_size` [bytes], so at most
flush_interval seconds of messages before the end are lost; without that record
(`ros2 bag record`) the bound is unknown, up to one chunk.

Hostile files. Whatever a file holds, a pass ends with valid results or a BagError, in time
about linear in the bytes that are read and memory bounded by the caps here (the mcap library
allocates whatever a record length says):

- Every record length is checked against the end of the file (or of its chunk) before anything
  is read, and records that are read into memory against MAX_CHUNK_BYTES (1 GiB; chunks are
  decompressed within the bounds of `compression`). Schema, channel and metadata records are
  read up to 1 MiB (their leading fields are what is used).
- A file that ends with a footer was finished: a record that runs past its end is damage, not a
  cut. Opcode 0x00 is in no MCAP record: zero-filled data is refused at its first byte, whatever
  the size of the file (a sparse 10 GiB file is refused at once). Records that hold no message
  (indexes, attachments, unknown opcodes, which the MCAP spec lets readers skip) are skipped up
  to MAX_SKIPPED_RECORDS plus one per known channel after each chunk, then refused.
- Every chunk that carries a CRC (its uncompressed_crc: CRC-32, zlib's, of its decompressed
  records) is checked before its records are walked: a mismatch is damage, refused naming the
  file and the chunk's offset (a flipped bit in a stored double would otherwise be scored as
  another value). A CRC of 0 means "not computed" (MCAP spec) and is not checked. rosbag2's and
  the mcap library's writers compute chunk CRCs. The cost is zlib.crc32 over the decompressed
  bytes, 5-7 % of the reading time: the 1-hour bag of `benchmarks/metrics_bags.py` (90 MiB of
  zstd chunks, 540 MiB decompressed) reads at 35.5 MiB/s of file with the check, 38.1 without;
  the study's 12 bags at 0.95 times the speed without it.
- Not checked: the data-end record's data_section_crc (rosbag2 and the mcap Python writer leave
  it 0, and checking it would mean reading the indexes this pass skips) and the footer's
  summary_crc (the summary is only used to list topics).
- Left as is: a chunk within the cap is decompressed whole, so a 32 KB file holding a zstd chunk
  of 1 GiB of zero records takes 1 GiB and about 3 s before it is refused.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from array import array
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from rbf_controller.bags.compression import MAX_CHUNK_BYTES, MessageInflater, decompress_chunk
from rbf_controller.bags.errors import BagError, MissingTopic, NothingReadable
from rbf_controller.bags.layout import bag_files, bag_layout, open_regular
from rbf_controller.bags.writer import LOSS_BOUND_METADATA

MCAP_MAGIC = b"\x89MCAP0\r\n"
# Record opcodes of the MCAP spec used here.
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
_OP_METADATA = 0x0C
# The fewest bytes each record's fixed fields take (MCAP spec); a shorter record is damage.
_MIN_RECORD_LENGTH = {_OP_FOOTER: 20, _OP_SCHEMA: 2 + 4 + 4 + 4, _OP_CHANNEL: 2 + 2 + 4 + 4 + 4, _OP_MESSAGE: 22,
                      _OP_CHUNK: 8 + 8 + 8 + 4 + 4 + 8, _OP_METADATA: 4 + 4, _OP_DATA_END: 4}
_FOOTER_LENGTH = 8 + 8 + 4  # summary start, summary offset start, summary crc
_MAX_CHUNK_HEADER = 8 + 8 + 8 + 4 + 4 + 2**16 + 8  # [bytes] a chunk's fields before its records
# Records that hold no message, schema or channel (indexes, attachments, metadata, unknown
# opcodes) a file may have: this many, plus one per known channel after each chunk (its message
# indexes). Unknown opcodes are skipped, as the spec allows, up to this bound.
MAX_SKIPPED_RECORDS = 65_536
_DEFINITION_READ = 2**20  # [bytes] read of a schema, channel or metadata record (its leading fields)
# Message record body: channel_id u16, sequence u32, log_time u64, publish_time u64, then data.
_MESSAGE_HEADER_SIZE = 2 + 4 + 8 + 8
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U16_U16 = struct.Struct("<HH")
_SIZE_CRC = struct.Struct("<QI")  # a chunk's uncompressed_size u64, uncompressed_crc u32
# Messages outside chunks (an unchunked file) are decoded in batches of this many.
_LOOSE_BATCH = 8192


@dataclass
class ChannelInfo:
    """A channel record: its topic, the name of its schema ("" without one), its encoding."""

    topic: str
    schema_name: str
    message_encoding: str


# Called with (buffer, payload starts (M,) int64, payload sizes (M,) int64, log times (M,) int64
# [ns], file) for the messages of one wanted topic found in one chunk, or in one batch of
# unchunked messages. Payloads compressed per message arrive decompressed.
BatchSink = Callable[[bytes, np.ndarray, np.ndarray, np.ndarray, Path], None]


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

    channels: dict[int, ChannelInfo] = field(default_factory=dict)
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

    The records (https://mcap.dev/spec) are walked with struct (why: the module docstring);
    every length is checked before it is used (the module's "Hostile files").

    sinks                {topic: sink}; the topics wanted (none: only channels are listed)
    check_channel        called with (file, channel) for each channel of a wanted topic; it
                         raises to refuse the channel, or returns False to pass over its messages
    message_compression  the bag's per-message compression ("" to recognise frames by magic)
    """

    def __init__(
        self,
        file: Path,
        sinks: Mapping[str, BatchSink] | None = None,
        check_channel: Callable[[Path, ChannelInfo], bool | None] | None = None,
        message_compression: str = "",
    ) -> None:
        self.file = file
        self.sinks = dict(sinks or {})
        self.check_channel = check_channel
        self.inflate = MessageInflater(message_compression, file)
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
        info = ChannelInfo(topic, schema_name, encoding)
        self.scan.channels[channel_id] = info
        if topic in self.sinks:
            if self.check_channel is not None and self.check_channel(self.file, info) is False:
                return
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
        uncompressed_size, uncompressed_crc = _SIZE_CRC.unpack_from(record, 16)
        compression, after = _prefixed_string(record, 28, len(record))
        (records_size,) = struct.unpack_from("<Q", record, after)
        if after + 8 + records_size != len(record):
            raise _corrupt(self.file, where, f"a chunk declares {records_size} bytes of records in "
                                             f"{len(record) - after - 8}")
        compressed = record[after + 8 :]
        data = decompress_chunk(compression, compressed, uncompressed_size, self.file)
        # CRC-32 of the decompressed records (the MCAP spec's uncompressed_crc); 0: not computed.
        if uncompressed_crc and zlib.crc32(data) != uncompressed_crc:
            raise _corrupt(self.file, where, f"a chunk whose records fail its CRC (their CRC-32 is "
                                             f"0x{zlib.crc32(data):08x}, the chunk says 0x{uncompressed_crc:08x}): "
                                             "damaged data")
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
        with open_regular(self.file) as stream:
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
    with open_regular(file) as stream:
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


@dataclass
class BagScan:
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


def scan_bag(source: Path, sinks: Mapping[str, BatchSink], expected_types: Mapping[str, str],
             optional: Collection[str] = ()) -> BagScan:
    """Run one `_Scanner` pass over each file of the bag at `source`, in recording order.

    sinks           {topic: sink}: where the payloads of each wanted topic go
    expected_types  {topic: message type} of the wanted topics; a channel of a wanted topic
                    that is not CDR or has another type (when it names one) is refused
    optional        wanted topics read only if they are what is expected: a channel of one of
                    them that is not is passed over (its sink gets nothing), not refused

    Raises NothingReadable if every file was cut before its first message, BagError for an
    empty bag or a damaged file.
    """
    layout = bag_layout(source)
    check_channel = partial(_check_channel_type, source, expected_types, frozenset(optional))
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
    return BagScan(source, layout.files, found_topics, wanted_counts, unclosed)


def _check_channel_type(source: Path, expected: Mapping[str, str], optional: frozenset[str], file: Path,
                        channel: ChannelInfo) -> bool:
    """Refuse a wanted channel that is not CDR or not of the type expected for its topic (an
    optional topic's: False, pass it over); True to read it."""
    try:
        _refuse_unexpected_channel(source, expected, file, channel)
    except BagError:
        if channel.topic in optional:
            return False
        raise
    return True


def _refuse_unexpected_channel(source: Path, expected: Mapping[str, str], file: Path, channel: ChannelInfo) -> None:
    if channel.message_encoding != "cdr":
        raise BagError(f"{source}: {channel.topic} in {file.name} is encoded as {channel.message_encoding!r}, not cdr")
    # An empty schema name (a channel without schema) is given the benefit of the doubt.
    wanted_type = expected[channel.topic]
    if channel.schema_name and channel.schema_name != wanted_type:
        raise BagError(f"{source}: {channel.topic} has type {channel.schema_name}, expected {wanted_type}")
