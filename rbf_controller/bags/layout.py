"""Which files make up a bag: the bag folder, its metadata.yaml and its split files.

A "bag" is whatever a user has on disk:

- a rosbag2 bag folder with `metadata.yaml`: its files are read in the order of
  `relative_file_paths` (what `ros2 bag record -s mcap` writes, split or not);
- a folder of split `.mcap` files without `metadata.yaml` (what a killed recorder leaves): the
  files are read in the order of their `_<index>` suffix, compared as numbers (`_2` before `_10`);
- a single `.mcap` file (a `metadata.yaml` path stands for its folder).

metadata.yaml also says how message payloads are compressed (`compression_mode: MESSAGE`), and
refuses what the reader cannot read (sqlite3 storage, whole-file compression) with the command
that converts it.

Hostile files. The checks are written by hand because nothing under the reader makes them:
PyYAML expands aliases and its errors span lines; Python's `open` blocks on a FIFO and reads
/dev/zero forever.

- Only regular files are opened (`open_regular`): the path is stat'ed first (a FIFO, device,
  socket or directory where a file belongs is refused by name), opened non-blocking and checked
  again by fstat. A file that cannot be opened (permission denied) or read (EIO: a failing
  disk, /proc/self/mem) and a folder that cannot be listed are refused by name too.
- metadata.yaml: at most METADATA_MAX_BYTES (4 MiB; rosbag2 writes a few KiB), UTF-8, parsed by
  the safe loader (libyaml's, which caps nesting) with anchors and aliases refused before
  anything is built (a "billion laughs" file cannot expand), every field used checked for its
  type; YAML errors in one line with their line and column.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from rbf_controller.bags.compression import MESSAGE_CODECS
from rbf_controller.bags.errors import BagError
from rbf_controller.core.params_file import YamlRefused, load_bounded_yaml

METADATA_MAX_BYTES = 4 * 2**20  # [bytes] a metadata.yaml (rosbag2's are a few KiB)
MAX_LISTED_FILES = 100_000  # files a metadata.yaml may list
_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
_SPLIT_INDEX = re.compile(r"^(?P<stem>.*)_(?P<index>\d+)$")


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


def _cannot_read(path: Path, error: OSError) -> BagError:
    return BagError(f"{path}: cannot read: {error.strerror or error}")


@contextmanager
def open_regular(path: Path) -> Iterator[BinaryIO]:
    """Open `path` for reading, only if it is a regular file: `with open_regular(path) as stream`.

    Anything else is refused before it is read: a FIFO (open would block until a writer
    comes), a device (/dev/zero never ends), a socket, a directory. The path is stat'ed first
    for a clear reason, opened non-blocking (a FIFO swapped in after the stat cannot block),
    and the opened descriptor is checked again. A read that fails inside the `with` (EIO: a
    failing disk, or /proc/self/mem, a regular file that no read succeeds on) is a BagError
    naming the file, as is an open that fails (permission denied).
    """
    status = _stat(path)
    if status is None:
        raise BagError(f"{path}: no such file")
    if not stat.S_ISREG(status.st_mode):
        raise BagError(f"{path}: {_file_kind(status.st_mode)}, not a regular file")
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as error:
        raise _cannot_read(path, error) from None
    try:
        mode = os.fstat(descriptor).st_mode
        if not stat.S_ISREG(mode):
            raise BagError(f"{path}: {_file_kind(mode)}, not a regular file")
        os.set_blocking(descriptor, True)
        stream = os.fdopen(descriptor, "rb")
    except BaseException:
        os.close(descriptor)
        raise
    with stream:
        try:
            yield stream
        except OSError as error:
            raise _cannot_read(path, error) from None


def _listing(folder: Path, pattern: str | None = None) -> list[Path]:
    """The entries of `folder` (those matching `pattern`), or a BagError naming it if it cannot
    be listed (a folder without read permission)."""
    try:
        return list(folder.glob(pattern) if pattern else folder.iterdir())
    except OSError as error:
        raise BagError(f"{folder}: cannot list the folder: {error.strerror or error}") from None


@dataclass(frozen=True)
class BagLayout:
    """The files of a bag, in recording order, and how its message payloads are compressed.

    message_compression  "zstd" or "lz4" when metadata.yaml says `compression_mode: MESSAGE`
                         (every payload is one compressed frame); "" otherwise, when payloads
                         are recognised by their frame magic instead (see `compression.MessageInflater`)
    """

    files: list[Path]
    message_compression: str = ""


def _yaml_type(value: object) -> str:
    """The YAML name of a parsed value's type, for "is a list, not a string" messages."""
    names = {dict: "a mapping", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
             float: "a number", type(None): "empty", bytes: "binary data"}
    return names.get(type(value), f"a {type(value).__name__}")



def load_metadata(metadata_path: str | Path) -> object:
    """Parse a rosbag2 metadata.yaml, refusing what no rosbag2 writes and what would not be
    bounded: a file over METADATA_MAX_BYTES, text that is not UTF-8, YAML anchors or aliases
    (a "billion laughs" file of a few hundred bytes expands to gigabytes when its values are
    walked); the checks are `core.params_file.load_bounded_yaml`'s, which every configuration
    file goes through too. Returns the parsed document, of whatever type it is; raises BagError
    (one line, YAML errors with their line and column).
    """
    path = Path(metadata_path)
    with open_regular(path) as stream:
        try:
            return load_bounded_yaml(stream, METADATA_MAX_BYTES, "a rosbag2 metadata file")
        except YamlRefused as refusal:
            raise BagError(f"{path}: {refusal}") from None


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


def _files_from_metadata(folder: Path, metadata_path: Path) -> BagLayout:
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
        if message_compression not in MESSAGE_CODECS:
            raise BagError(
                f"{folder}: metadata.yaml says every message is compressed with "
                f"{compression_format[:100]!r}; readable: {', '.join(MESSAGE_CODECS)} "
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
    return BagLayout(files, message_compression)


def bag_layout(path: str | Path) -> BagLayout:
    """The files of the bag at `path` (see `bag_files`) and how its payloads are compressed."""
    bag = Path(path)
    status = _stat(bag)
    if status is None:
        raise BagError(f"{bag}: no such file or folder")
    if stat.S_ISREG(status.st_mode):
        if bag.name != "metadata.yaml":
            return BagLayout([bag])
        folder = bag.parent
    elif stat.S_ISDIR(status.st_mode):
        if bag.name == "metadata.yaml":
            raise BagError(f"{bag}: a directory, not a rosbag2 metadata file")
        folder = bag
    else:
        raise BagError(f"{bag}: {_file_kind(status.st_mode)}, not a bag file or folder")
    metadata_path = folder / "metadata.yaml"
    layout = _files_from_metadata(folder, metadata_path) if _stat(metadata_path) is not None else BagLayout([])
    if not layout.files:
        files = []
        for file in _listing(folder, "*.mcap"):
            file_status = _stat(file)
            if file_status is None:  # a dangling symlink
                continue
            if not stat.S_ISREG(file_status.st_mode):
                raise BagError(f"{file}: {_file_kind(file_status.st_mode)}, where an MCAP file is expected")
            files.append(file)
        layout = BagLayout(sorted(files, key=_split_sort_key), layout.message_compression)
    if not layout.files:
        other = sorted(f.name for f in _listing(folder) if f.suffix in (".db3", ".zstd"))
        hint = f" (found {', '.join(other)}: not MCAP storage)" if other else ""
        raise BagError(f"{folder}: no .mcap files in this folder{hint}")
    return layout


def bag_files(path: str | Path) -> list[Path]:
    """Return the MCAP files of the bag at `path`, in recording order.

    path  a rosbag2 bag folder (with or without metadata.yaml), a .mcap file, or a metadata.yaml

    Raises BagError if the path does not exist or holds no MCAP file.
    """
    return bag_layout(path).files
