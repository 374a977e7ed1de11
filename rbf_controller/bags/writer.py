"""Streaming writer of a rosbag2 bag folder with MCAP storage, as `ros2 bag record -s mcap` (Jazzy).

A bag folder holds `<folder name>_0.mcap` and, once the bag is closed, `metadata.yaml`. The MCAP
file is what rosbag2's MCAP storage writes (the texts in it, schemas, QoS profiles and the bag
metadata, come from `rosbag2_format`):

- MCAP header profile `ros2`; one schema per message type (`rosbag2_format.message_definition`).
- one channel per topic, message encoding `cdr`, channel metadata `offered_qos_profiles` and
  `topic_type_hash` (the type's RIHS01 hash, "" when unknown).
- chunked, with message indexes, chunk indexes, statistics, repeated schemas and channels, and
  summary offsets; compression (zstd, lz4) is per chunk inside the MCAP file, so metadata.yaml
  says `compression_format: ''` and `compression_mode: ''`, as bags written with the MCAP
  storage preset `zstd_fast` do.
- a Metadata record named `rosbag2` whose `serialized_metadata` is the bag metadata as YAML; the
  Jazzy MCAP reader uses it to know the metadata version of `offered_qos_profiles` (without it,
  it parses them as version 8 integers).
- a Metadata record named `rbf_controller.recorder` (`LOSS_BOUND_METADATA`), written at open,
  with `flush_interval` [s] and `chunk_size` [bytes] as decimal strings: what a killed recorder can
  have lost (see below), so a reader of an unfinished bag can say so.

The MCAP records are written by the mcap library's Writer; rosbags' rosbag2 Writer is no
replacement: it writes its file through its own storage, with no flush interval and no way
back from a failed write, and its metadata.yaml is not rosbag2's (see `rosbag2_format`).

Memory stays bounded whatever the length of the bag: the mcap Writer holds one chunk (about
`chunk_size` bytes) and one index entry per finished chunk; this module holds per-topic counters.

What reaches the file, and when. A chunk is finished and appended to the file when it holds
`chunk_size` bytes, or when its first message is `flush_interval` seconds old (steady clock,
checked at each message and by `flush_if_due`, which the recorder calls periodically), whichever
comes first. A process killed outright (SIGKILL, a crash) therefore leaves a file that holds
every message received more than about `flush_interval` before the kill, and no partial record
(see "Failures"). The file is written with `pwrite` at each chunk, so it is in the kernel's
hands at once; no fsync but at close: a power cut can lose more.

Failures. The mcap Writer writes into memory (`_PendingBytes`), and the bytes go to the file a
finished chunk at a time. A write that fails (ENOSPC, EIO, EDQUOT, ...) is cut back off the file,
which then ends after its last complete chunk; every later write is refused (`BagWriteFailed`).
`close()` then finishes the file for what it holds: the counts and the Writer's summary are set
back to the last complete chunk, and the summary (or, if that does not fit, a bare data-end
record and footer) and metadata.yaml are written if the disk lets them. So that a full disk
still lets them, `reserve` bytes (`FINISH_RESERVE`) are allocated at open in a file that is
unlinked at once and only held open: they are given back before the ending is written, and the
kernel gives them back by itself when the process dies, so nothing is left behind.

Nothing here imports rclpy: the recorder node converts what it learns from the ROS graph into
plain values (type names, `QosOffer`s) before calling in.
"""

from __future__ import annotations

import importlib
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.exceptions import UnsupportedCompressionError
from mcap.records import DataEnd, Footer
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY, MCAP0_MAGIC, CompressionType, IndexType, Writer

from rbf_controller.bags import rosbag2_format
from rbf_controller.bags.errors import BagWriteFailed, BagWriterError
from rbf_controller.bags.rosbag2_format import (
    NO_MESSAGE_START_NS,
    SERIALIZATION_FORMAT,
    MessageDefinition,
    TopicRecord,
    bag_metadata,
    interface_share_dirs,
    message_definition,
    metadata_yaml,
    split_type_name,
)

PACKAGE = "rbf_controller"
DEFAULT_CHUNK_SIZE = 1024 * 1024  # [bytes] uncompressed chunk size (the mcap Python writer's default)
# [s] longest time a message waits in an unfinished chunk: what a killed recorder can lose
DEFAULT_FLUSH_INTERVAL = 1.0
# Name of the MCAP Metadata record holding flush_interval and chunk_size (bag readers rely on it).
LOSS_BOUND_METADATA = "rbf_controller.recorder"
# [bytes] of disk held back while recording, for the summary and metadata.yaml after a full disk:
# a summary takes about 100 bytes per chunk (1 MiB: about 10,000 chunks, 2.8 h at one a second)
# plus the schemas and channels; metadata.yaml about 1 KiB per topic.
FINISH_RESERVE = 1024 * 1024
COMPRESSIONS = ("none", "zstd", "lz4")
# The module the mcap Writer needs for each chunk compression, and the pip package that has it.
COMPRESSOR_MODULES = {"zstd": ("zstandard", "zstandard"), "lz4": ("lz4.frame", "lz4")}


def _library_string() -> str:
    try:
        from importlib.metadata import version

        own_version = version(PACKAGE)
    except Exception:  # not installed as a distribution: still say who wrote the file
        own_version = "unknown"
    return f"{PACKAGE} {own_version} bag_writer; {MCAP_LIBRARY}"


_COMPRESSION_TYPES = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


def check_compression(compression: str) -> str:
    """Return `compression` if it is usable here; ValueError naming the choices or the missing
    Python package otherwise."""
    if compression not in _COMPRESSION_TYPES:
        raise ValueError(f"compression {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    if compression in COMPRESSOR_MODULES:
        module, package = COMPRESSOR_MODULES[compression]
        try:
            importlib.import_module(module)
        except ImportError:
            raise ValueError(
                f"compression {compression!r} needs the Python package '{package}' (pip install {package})"
            ) from None
    return compression


def check_flush_interval(flush_interval) -> float:
    """`flush_interval` [s] as a float if it is a positive, finite number of seconds; ValueError
    saying why otherwise."""
    if isinstance(flush_interval, bool) or not isinstance(flush_interval, (int, float)):
        raise ValueError(f"flush_interval = {flush_interval!r} must be a number of seconds")
    if not math.isfinite(flush_interval) or flush_interval <= 0:
        raise ValueError(f"flush_interval = {flush_interval!r} must be a positive, finite number of seconds")
    return float(flush_interval)


@dataclass
class _TimeSpan:
    """Earliest and latest log time seen [ns]."""

    first_ns: int | None = None
    last_ns: int | None = None

    def add(self, time_ns: int) -> None:
        if self.first_ns is None or time_ns < self.first_ns:
            self.first_ns = time_ns
        if self.last_ns is None or time_ns > self.last_ns:
            self.last_ns = time_ns


class _PendingBytes:
    """The stream the mcap Writer writes into: bytes held in memory until `commit()` writes them
    at the end of the file.

    Why not the file itself: a write that fails halfway (a full disk) would leave a partial
    record in the file and the Writer's state (chunk indexes, statistics) half updated. Here the
    Writer's writes always succeed, its calls are complete when `commit()` runs, and a failed
    commit is cut back off the file, which so always ends at a record boundary (`committed`).
    Holds at most one finished chunk with its message indexes: the bag commits after each.
    """

    def __init__(self, fd: int):
        self._fd = fd
        self._parts: list[bytes] = []
        self._size = 0
        self.committed = 0  # [bytes] in the file, all complete records

    def write(self, data) -> int:
        self._parts.append(bytes(data))
        self._size += len(data)
        return len(data)

    def tell(self) -> int:
        """Where the Writer's next byte goes in the file (its offsets for indexes)."""
        return self.committed + self._size

    def flush(self) -> None:
        """Called by the Writer's own flush(); the file is written by commit() alone."""

    @property
    def pending(self) -> int:
        """[bytes] written by the Writer and not yet in the file."""
        return self._size

    def commit(self) -> None:
        """Append the pending bytes to the file; on OSError, cut the file back to `committed`
        (dropping the pending bytes) and raise it."""
        data = memoryview(b"".join(self._parts))
        self._parts.clear()
        self._size = 0
        written = 0
        try:
            while written < len(data):
                # pwrite at an explicit offset: no file position to restore after a cut-back
                written += os.pwrite(self._fd, data[written:], self.committed + written)
        except OSError:
            self.cut_back()
            raise
        self.committed += written

    def cut_back(self) -> None:
        """Drop what is pending and anything past `committed` in the file."""
        self._parts.clear()
        self._size = 0
        try:
            os.ftruncate(self._fd, self.committed)
        except OSError:
            pass  # nothing more to do: a reader stops at the partial record


def _bare_ending() -> bytes:
    """A data-end record, a footer without summary, and the closing magic: the smallest valid
    end of an MCAP file (readers then find the messages by a linear pass)."""
    builder = RecordBuilder()
    DataEnd(0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return bytes(builder.end()) + MCAP0_MAGIC


class BagWriter:
    """Writes one rosbag2 bag folder (MCAP storage, a single file), message by message.

    ```
    with BagWriter(Path("run1"), compression="zstd") as bag:
        channel = bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", qos_yaml)
        bag.write(channel, cdr_bytes, log_time_ns, publish_time_ns)
        bag.flush_if_due()  # now and then when no message comes: ends a chunk that is old enough
    ```
    `close()` (or leaving the `with` block) finishes the MCAP file and writes metadata.yaml.
    A failed write raises `BagWriteFailed`; the bag then takes no more messages, and `close()`
    finishes what the file holds (see the module's "Failures").
    """

    def __init__(
        self,
        folder: Path | str,
        *,
        compression: str = "none",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval: float = DEFAULT_FLUSH_INTERVAL,
        share_dirs: Sequence[Path] | None = None,
        clock: Callable[[], float] = time.monotonic,
        reserve: int = FINISH_RESERVE,
    ):
        """Create `folder` (refused if it exists and is not empty) and start its MCAP file.

        `chunk_size` [bytes] is the uncompressed size at which a chunk is finished;
        `flush_interval` [s] the longest time a chunk stays unfinished after its first message
        (timed by `clock`, a steady clock in seconds); `reserve` [bytes] the disk held back to
        finish the bag after a full disk (0: none); `share_dirs` overrides where interface
        definitions are looked up (default: `interface_share_dirs()`).
        """
        try:
            check_compression(compression)
            flush_interval = check_flush_interval(flush_interval)
        except ValueError as error:
            raise BagWriterError(str(error)) from None
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise BagWriterError(f"chunk_size = {chunk_size!r} must be a positive number of bytes")
        self.folder = Path(folder)
        if self.folder.exists():
            if not self.folder.is_dir():
                raise BagWriterError(f"bag folder {self.folder} exists and is not a folder")
            if any(self.folder.iterdir()):
                raise BagWriterError(
                    f"bag folder {self.folder} already exists and is not empty; "
                    "choose another output or remove it"
                )
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise BagWriterError(f"cannot create bag folder {self.folder}: {error}") from None
        self.compression = compression
        self.chunk_size = chunk_size
        self.flush_interval = flush_interval
        self._clock = clock
        self.file_name = f"{self.folder.name}_0.mcap"
        self.mcap_path = self.folder / self.file_name
        self.metadata_path = self.folder / "metadata.yaml"
        self._share_dirs = interface_share_dirs() if share_dirs is None else list(share_dirs)
        self._reserve_fd = self._hold_reserve(reserve)
        try:
            self._fd = os.open(self.mcap_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        except OSError as error:
            self._release_reserve()
            raise BagWriterError(f"cannot create {self.mcap_path}: {error}") from None
        self._stream = _PendingBytes(self._fd)
        try:
            self._mcap = Writer(
                self._stream,
                chunk_size=chunk_size,
                compression=_COMPRESSION_TYPES[compression],
                index_types=IndexType.ALL,
                repeat_channels=True,
                repeat_schemas=True,
                use_chunking=True,
                use_statistics=True,
                use_summary_offsets=True,
            )
        except UnsupportedCompressionError as error:
            os.close(self._fd)
            self._release_reserve()
            raise BagWriterError(f"compression {compression!r} is not available: {error}") from None
        # Writer.flush() finishes the chunk in progress (recent mcap, e.g. 1.6; it calls its
        # stream's flush, a no-op here); older Writers only have the private method it calls.
        self._end_chunk_in_writer = getattr(self._mcap, "flush", None) or self._mcap._Writer__finalize_chunk
        self._topics: dict[str, TopicRecord] = {}
        self._topics_by_channel: dict[int, TopicRecord] = {}
        self._schema_ids: dict[str, int] = {}
        self.definitions: dict[str, MessageDefinition] = {}
        self._span = _TimeSpan()
        self._closed = False
        self._final_metadata: dict | None = None
        self.failure: BagWriteFailed | None = None  # the write that failed, if one did
        # What the file holds: per-channel counts and log-time span at the last commit.
        self._committed_counts: dict[int, int] = {}
        self._committed_span = _TimeSpan()
        self._chunk_started: float | None = None  # clock time [s] of the unfinished chunk's first message
        self._mcap.start(profile="ros2", library=_library_string())
        self._mcap.add_metadata(LOSS_BOUND_METADATA, {"flush_interval": repr(flush_interval),
                                                      "chunk_size": str(chunk_size)})
        try:
            self._commit()
        except BagWriteFailed as error:
            os.close(self._fd)
            self._release_reserve()
            raise BagWriterError(str(error)) from None

    def _hold_reserve(self, size: int) -> int | None:
        """Allocate `size` bytes in an unlinked file next to the bag; its descriptor (None for 0)."""
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise BagWriterError(f"reserve = {size!r} must be a number of bytes >= 0")
        if size == 0:
            return None
        path = self.folder / f".{self.folder.name}.reserve"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as error:
            raise BagWriterError(f"cannot create {path}: {error}") from None
        try:
            os.unlink(path)
            os.posix_fallocate(fd, 0, size)
        except OSError as error:
            os.close(fd)
            path.unlink(missing_ok=True)
            raise BagWriterError(
                f"cannot hold back {size} bytes in {self.folder} to finish the bag if the disk fills: {error}"
            ) from None
        return fd

    def _release_reserve(self) -> None:
        if self._reserve_fd is not None:
            os.close(self._reserve_fd)
            self._reserve_fd = None

    # -- topics and messages --------------------------------------------------------------

    def add_topic(
        self,
        name: str,
        type_name: str,
        offered_qos_profiles: str,
        type_description_hash: str | None = None,
    ) -> int:
        """Register topic `name` of type `type_name` (`pkg/msg/Type`); returns its channel id.

        `offered_qos_profiles` is the YAML string of `serialize_offered_qos_profiles`.
        `type_description_hash` defaults to the hash of the installed type description.
        The definition found is in `self.definitions[type_name]`.
        """
        self._check_writable()
        if name in self._topics:
            raise BagWriterError(f"topic {name} is already in the bag")
        try:
            package, namespace, short_name = split_type_name(type_name)
        except ValueError as error:
            raise BagWriterError(str(error)) from None
        type_name = f"{package}/{namespace}/{short_name}"
        schema_id = self._schema_ids.get(type_name)
        if schema_id is None:
            definition = message_definition(type_name, self._share_dirs)
            self.definitions[type_name] = definition
            schema_id = self._mcap.register_schema(
                name=type_name, encoding=definition.encoding, data=definition.text.encode("utf-8")
            )
            self._schema_ids[type_name] = schema_id
        if type_description_hash is None:
            type_description_hash = rosbag2_format.type_description_hash(type_name, self._share_dirs)
        channel_id = self._mcap.register_channel(
            topic=name,
            message_encoding=SERIALIZATION_FORMAT,
            schema_id=schema_id,
            metadata={
                "offered_qos_profiles": offered_qos_profiles,
                "topic_type_hash": type_description_hash,
            },
        )
        record = TopicRecord(name, type_name, offered_qos_profiles, type_description_hash, channel_id)
        self._topics[name] = record
        self._topics_by_channel[channel_id] = record
        if self._stream.pending:  # the Writer finished a full chunk
            self._commit()
        return channel_id

    def write(self, channel_id: int, cdr_bytes: bytes, log_time_ns: int, publish_time_ns: int,
              sequence: int = 0) -> None:
        """Append one serialized (CDR) message to topic `channel_id`.

        `log_time_ns` is the time of receipt [ns], `publish_time_ns` the time it was sent [ns];
        `sequence` is an optional per-channel message counter. Raises BagWriteFailed when the
        chunk it completes cannot be written (the message is then lost with that chunk).
        """
        self._check_writable()
        record = self._topics_by_channel.get(channel_id)
        if record is None:
            raise BagWriterError(f"channel {channel_id} was not added to bag {self.folder}")
        self._mcap.add_message(channel_id=channel_id, log_time=log_time_ns, data=cdr_bytes,
                               publish_time=publish_time_ns, sequence=sequence)
        record.message_count += 1
        self._span.add(log_time_ns)
        if self._stream.pending:  # this message filled the chunk and the Writer finished it
            self._commit()
        elif self._chunk_started is None:
            self._chunk_started = self._clock()
        elif self._clock() - self._chunk_started >= self.flush_interval:
            self._end_chunk()

    def flush_if_due(self, ahead: float = 0.0) -> bool:
        """Finish and write the chunk in progress if its first message is `flush_interval` old,
        or will be within `ahead` [s] (the time until the caller's next call). Returns whether it
        wrote a chunk; raises BagWriteFailed as `write` does."""
        if self._closed or self.failure is not None or self._chunk_started is None:
            return False
        if self._clock() + ahead - self._chunk_started < self.flush_interval:
            return False
        self._end_chunk()
        return True

    def flush(self) -> None:
        """Finish and write the chunk in progress now, however full or old it is."""
        self._check_writable()
        self._end_chunk()

    def _end_chunk(self) -> None:
        self._end_chunk_in_writer()
        if self._stream.pending:
            self._commit()
        self._chunk_started = None

    def _commit(self) -> None:
        """Write what the Writer produced to the file, and note what the file now holds."""
        try:
            self._stream.commit()
        except OSError as error:
            self.failure = BagWriteFailed(f"cannot write {self.mcap_path}: {error}", error)
            raise self.failure from None
        self._committed_counts = {record.channel_id: record.message_count for record in self._topics.values()}
        self._committed_span = replace(self._span)
        self._chunk_started = None

    # -- state ----------------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        """Messages written so far, all topics (some may still wait in the unfinished chunk)."""
        return sum(topic.message_count for topic in self._topics.values())

    @property
    def messages_in_file(self) -> int:
        """Messages the file holds in complete chunks (what a reader would find if the process
        were killed now)."""
        return sum(self._committed_counts.values())

    @property
    def topics(self) -> list[TopicRecord]:
        return list(self._topics.values())

    @property
    def closed(self) -> bool:
        return self._closed

    def metadata(self) -> dict:
        """The bag metadata as it stands now (what close() writes)."""
        if self._span.first_ns is None:
            starting_time_ns, duration_ns = NO_MESSAGE_START_NS, 0
        else:
            starting_time_ns = self._span.first_ns
            duration_ns = self._span.last_ns - self._span.first_ns
        return bag_metadata(relative_file_path=self.file_name, topics=self.topics,
                            starting_time_ns=starting_time_ns, duration_ns=duration_ns)

    # -- closing --------------------------------------------------------------------------

    def close(self) -> dict:
        """Finish the MCAP file (last chunk, indexes, summary) and write metadata.yaml.

        Returns the metadata written. Calling it again does nothing and returns it again.

        If a write failed, now or before (`failure`), the file is finished for what it holds,
        the counts set back to that, and BagWriteFailed is raised after everything was tried;
        its `kept`, `ending` ("summary", "bare": data end and footer without summary, or "none":
        the file stops after its last complete chunk) and `metadata_written` say what is left.
        BagWriteFailed is also raised when only the ending or metadata.yaml could not be written.
        """
        if self._closed:
            return self._final_metadata
        self._closed = True
        try:
            self._release_reserve()  # the room the ending and metadata.yaml may need
            ending, ending_error = self._finish_file()
        finally:
            try:
                os.close(self._fd)
            except OSError:
                pass  # whatever close could report, fsync already has
        metadata = self.metadata()
        self._final_metadata = metadata
        metadata_error = None
        # Written to a temporary name and renamed, so a crash never leaves a half metadata.yaml.
        temporary = self.metadata_path.with_name(self.metadata_path.name + ".part")
        try:
            temporary.write_text(metadata_yaml(metadata), encoding="utf-8")
            os.replace(temporary, self.metadata_path)
        except OSError as error:
            metadata_error = f"cannot write {self.metadata_path}: {error}"
            try:
                temporary.unlink(missing_ok=True)
            except OSError:
                pass
        if self.failure is None and ending_error is None and metadata_error is None:
            return metadata
        reasons = [str(self.failure)] if self.failure is not None else []
        reasons += [reason for reason in (ending_error, metadata_error) if reason]
        failed = BagWriteFailed("; ".join(reasons), self.failure.os_error if self.failure else None)
        failed.kept = metadata["message_count"]
        failed.ending = ending
        failed.metadata_written = metadata_error is None
        raise failed

    def _finish_file(self) -> tuple[str, str | None]:
        """Write the last chunk and the summary, or as much of an ending as the disk takes.

        Returns how the file ends ("summary", "bare" or "none") and why not with a summary.
        """
        if self.failure is None:
            try:
                self._end_chunk()
            except BagWriteFailed:
                pass  # noted in self.failure; the file is finished for what it holds
        summary_possible = self._forget_unwritten() if self.failure is not None else True
        ending_error = "the mcap Writer's summary state was not found" if not summary_possible else None
        if summary_possible:
            try:
                self._mcap.add_metadata("rosbag2", {"serialized_metadata": metadata_yaml(self.metadata(),
                                                                                         wrapped=False)})
                self._mcap.finish()
                self._stream.commit()
                os.fsync(self._fd)
                return "summary", None
            except OSError as error:
                self._stream.cut_back()
                ending_error = f"cannot write the summary of {self.mcap_path}: {error}"
        try:
            self._stream.write(_bare_ending())
            self._stream.commit()
            os.fsync(self._fd)
            return "bare", ending_error
        except OSError as error:
            self._stream.cut_back()
            return "none", f"{ending_error}; nor its bare ending: {error}"

    def _forget_unwritten(self) -> bool:
        """After a failed write: set the counts, and the Writer's summary state, back to what
        the file holds (its complete chunks), so the summary and metadata.yaml describe the file.

        The Writer keeps that state in private attributes (mcap 1.x); False if they are not
        there, and the file can then only get a bare ending.
        """
        for record in self._topics.values():
            record.message_count = self._committed_counts.get(record.channel_id, 0)
        self._span = replace(self._committed_span)
        in_file = self._stream.committed
        writer = self._mcap
        try:
            chunk_indexes = writer._Writer__chunk_indices
            metadata_indexes = writer._Writer__metadata_indexes
            attachment_indexes = writer._Writer__attachment_indexes
            statistics = writer._Writer__statistics
            chunk_builder = writer._Writer__chunk_builder
        except AttributeError:
            return False
        chunk_indexes[:] = [index for index in chunk_indexes if index.chunk_start_offset < in_file]
        metadata_indexes[:] = [index for index in metadata_indexes if index.offset < in_file]
        attachment_indexes[:] = [index for index in attachment_indexes if index.offset < in_file]
        counts = {channel: count for channel, count in self._committed_counts.items() if count}
        statistics.chunk_count = len(chunk_indexes)
        statistics.metadata_count = len(metadata_indexes)
        statistics.attachment_count = len(attachment_indexes)
        statistics.message_count = sum(counts.values())
        statistics.channel_message_counts = defaultdict(int, counts)
        statistics.message_start_time = self._span.first_ns or 0
        statistics.message_end_time = self._span.last_ns or 0
        if chunk_builder is not None:
            chunk_builder.reset()  # messages of a chunk that could not be written
        return True

    def _check_writable(self) -> None:
        if self._closed:
            raise BagWriterError(f"bag {self.folder} is closed")
        if self.failure is not None:
            raise BagWriterError(f"bag {self.folder} takes no more messages after: {self.failure}")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


__all__ = [
    "BagWriteFailed",
    "BagWriter",
    "BagWriterError",
    "COMPRESSIONS",
    "DEFAULT_FLUSH_INTERVAL",
    "LOSS_BOUND_METADATA",
    "check_compression",
    "check_flush_interval",
]
