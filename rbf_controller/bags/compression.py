"""Decompression of MCAP chunks and of single message payloads (zstd, lz4), within bounds.

Chunks may be compressed with zstd or lz4, or not at all. Message payloads may be compressed one
by one (`ros2 bag record --compression-mode message`: each payload one whole zstd or lz4 frame):
metadata.yaml's `compression_mode: MESSAGE` and `compression_format` say so, and without that a
payload starting with the zstd (28 b5 2f fd) or lz4 frame magic (04 22 4d 18) is decompressed,
which a plain CDR payload (00 00 or 00 01) cannot be mistaken for. A "not plain CDR" error names
compression as a possible cause (`not_cdr_hint`).

The bounds are checked here by hand because the codecs allocate what a frame header says: a
chunk's declared uncompressed size must be within MAX_CHUNK_BYTES (1 GiB) and within what its
compressed bytes can expand to (zstd 32768:1, lz4 256:1) before a buffer is allocated, the
frame's own content size must agree, and the result must have the declared size. Payloads
compressed per message are checked the same way, with MAX_CHUNK_BYTES for a whole batch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rbf_controller.bags.errors import BagError, one_line

try:  # The same optional codecs the mcap library itself uses for chunk compression.
    import zstandard
except ImportError:  # pragma: no cover - both are installed by requirements.txt via mcap
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

MAX_CHUNK_BYTES = 2**30  # [bytes] a chunk's records, compressed or not, and a message
# The most bytes one compressed byte can become: zstd's RLE block (4 bytes -> 128 KiB), lz4's
# 255-byte match-length steps; plus a frame's worth of slack [bytes].
_MAX_EXPANSION = {"zstd": 2**17 // 4, "lz4": 256}
_EXPANSION_SLACK = 2**17


def _expansion_bound(compression: str, compressed_size: int) -> int:
    """The most bytes `compressed_size` bytes of zstd or lz4 can decompress to [bytes]."""
    return _MAX_EXPANSION[compression] * compressed_size + _EXPANSION_SLACK


def decompress_chunk(compression: str, compressed: bytes, uncompressed_size: int, file: Path) -> bytes:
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
        raise BagError(f"{file}: corrupt {compression} chunk: {one_line(error)}") from None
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
MESSAGE_CODECS = {"zstd": _ZSTD_FRAME_MAGIC, "lz4": _LZ4_FRAME_MAGIC}
_CODEC_OF_MAGIC = {magic: name for name, magic in MESSAGE_CODECS.items()}
_COMPRESSION_HINT = ("; a bag recorded with `--compression-mode message` has compressed payloads: "
                     "zstd and lz4 frames are read, other formats are not")
_INFLATE_PIECE = 1 << 20  # [bytes] read at a time from a frame that states no content size


def not_cdr_hint(payload_head: bytes | memoryview) -> str:
    """The compression hint for a payload that does not start like plain CDR, else ""."""
    head = bytes(payload_head[:2])
    return "" if head in (b"\x00\x00", b"\x00\x01") else _COMPRESSION_HINT


class MessageInflater:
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
                           f"({one_line(error)}); is the bag compressed per message with another format?") from None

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
