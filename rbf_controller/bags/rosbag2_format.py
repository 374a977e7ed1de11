"""What rosbag2 (Jazzy: rosbag2 0.26, bag metadata version 9) writes as text into a bag, made
here by hand from the installed interface files and the publishers' QoS.

- The schema of each message type (encoding `ros2msg`, named `pkg/msg/Type`): the complete .msg
  text, the type's own .msg file, then for each nested type a line of 80 `=`, a line
  `MSG: pkg/Type` and that type's .msg file (rosbag2_cpp's LocalMessageDefinitionSource;
  ros2/rosbag2 docs/message_definition_encoding.md). IDL is the fallback when no .msg file
  exists, as in rosbag2. The type's RIHS01 hash is read from the `.json` type description that
  rosidl installs next to it.
- A channel's `offered_qos_profiles`: the YAML list of the publishers' offered QoS, policies by
  name (since metadata version 9).
- metadata.yaml, and the same document in the MCAP `rosbag2` Metadata record.

Why by hand (measured against the rosbag2 bags in the test fixtures, with rosbags 0.11.9 and
mcap-ros2-support 0.6): no library writes the same bytes as rosbag2.

- Message definitions: rosbags' `Typestore.generate_msgdef(type, ros_version=2)`
  (`Stores.ROS2_JAZZY`) rebuilds the text from parsed types, dropping comments, blank lines and
  default values and qualifying nested names (`test_msgs/BasicTypes[3]` for `BasicTypes[3]`):
  std_msgs/msg/String is 12 bytes against the 263 rosbag2 stored in the talker fixture,
  test_msgs/msg/Arrays 2,000 against the 2,462 rosbag2's C++ writer stored in cdr_test.
  mcap_ros2's writer takes the text as given. The text made here is the fixture's byte for byte
  (test_recorder.py: test_definition_text_is_byte_for_byte_what_rosbag2_writes).
- QoS profiles: rosbags' `dump_qos_v8`/`dump_qos_v9`, dumped with ruamel.yaml as its writer
  does, sort the keys (`avoid_ros_namespace_conventions` first) and write v8 durations in flow
  style (`deadline: {nsec: 0, sec: 0}`); rosbag2 writes the policies in its own order, in block
  style, as `serialize_offered_qos_profiles` does.
- metadata.yaml: rosbags builds it only inside its Writer.close, with sorted keys,
  `ros_distro: rosbags`, `custom_data: null`, offered_qos_profiles as a YAML list instead of a
  string, and the file named `<bag>.mcap`. `metadata_yaml` writes rosbag2's key order; its text
  differs from cdr_test's only in whitespace (yaml-cpp indents a list two spaces under its key
  and ends without a newline): the same YAML document, left so for the bag format to stay as is.
"""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import yaml

from rbf_controller.bags.errors import BagWriterError

ROSBAG2_METADATA_VERSION = 9  # rosbag2 0.26 (Jazzy): QoS policies serialised by name
ROS_DISTRO = "jazzy"
STORAGE_IDENTIFIER = "mcap"
SERIALIZATION_FORMAT = "cdr"
DEFINITION_SEPARATOR = "=" * 80
# Start time rosbag2 writes for a bag with no message (std::chrono::nanoseconds::max()).
NO_MESSAGE_START_NS = 2**63 - 1
# Field types of .msg files that are no message of their own. rosbag2's list lacks `wstring`
# (it would then look for a file `pkg/wstring`); bounded strings (`string<=N`) never match the
# field-type pattern below.
PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
# The field type at the start of a .msg line, with an optional array suffix ([], [N], [<=N]);
# the same pattern as rosbag2's MSG_FIELD_TYPE_REGEX, so the same dependencies are found.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
# `#include "pkg/msg/Type.idl"` lines of .idl files (rosbag2's IDL_FIELD_TYPE_REGEX).
_IDL_INCLUDE = re.compile(r"(?:^|\n)#include\s+(?:\"|<)([a-zA-Z0-9_/]+)\.idl(?:\"|>)")
_ROS_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$")
_MAX_DEFINITION_DEPTH = 50  # nested types followed at most; rosbag2 has the same guard

HISTORY_NAMES = ("system_default", "keep_last", "keep_all", "unknown")
RELIABILITY_NAMES = ("system_default", "reliable", "best_effort", "best_available", "unknown")
DURABILITY_NAMES = ("system_default", "transient_local", "volatile", "best_available", "unknown")
LIVELINESS_NAMES = ("system_default", "automatic", "manual_by_topic", "best_available", "unknown")
INFINITE_DURATION_NS = 2**63 - 1  # RMW_DURATION_INFINITE: 9223372036 s + 854775807 ns


# ---------------------------------------------------------------------------------------------
# Message definitions


@dataclass(frozen=True)
class MessageDefinition:
    """The schema of a message type as rosbag2 stores it.

    `encoding` is `ros2msg`, `ros2idl`, or `unknown` (no definition found: `text` is then "" and
    `missing` names the type whose file was not found).
    """

    type_name: str
    encoding: str
    text: str
    missing: str = ""


class _DefinitionNotFound(Exception):
    pass


def interface_share_dirs() -> list[Path]:
    """The `share` folders to search for interface files, in the order ament would.

    AMENT_PREFIX_PATH covers a sourced ROS install or colcon workspace; the interpreter's prefix
    covers the ROS wheels of a virtual environment, which are not on AMENT_PREFIX_PATH.
    (ament_index_python looks only at AMENT_PREFIX_PATH, hence this short search by hand.)
    """
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    dirs: list[Path] = []
    for prefix in prefixes:
        share = Path(prefix) / "share"
        if share not in dirs:
            dirs.append(share)
    return dirs


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """`pkg/msg/Type` or `pkg/Type` → (pkg, namespace, Type); ValueError for anything else."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise ValueError(f"{type_name!r} is not a ROS interface type name like 'pkg/msg/Type'")
    package, namespace, name = match.groups()
    return package, namespace or "msg", name


def _find_interface_file(type_name: str, extension: str, share_dirs: Sequence[Path]) -> Path:
    package, namespace, name = split_type_name(type_name)
    for share in share_dirs:
        candidate = share / package / namespace / f"{name}{extension}"
        if candidate.is_file():
            return candidate
    raise _DefinitionNotFound(type_name)


def msg_dependencies(msg_text: str, package: str) -> set[str]:
    """The non-primitive field types a .msg text uses, as `pkg/Type`.

    A bare `Type` means the same package, except `Header`, which means `std_msgs/Header`.
    """
    dependencies = set()
    for match in _MSG_FIELD_TYPE.finditer(msg_text):
        field_type = match.group(1)
        if field_type in PRIMITIVE_TYPES:
            continue
        if "/" not in field_type:
            field_type = "std_msgs/Header" if field_type == "Header" else f"{package}/{field_type}"
        dependencies.add(field_type)
    return dependencies


def idl_dependencies(idl_text: str) -> set[str]:
    """The types an .idl text includes, as `pkg/msg/Type`."""
    return {match.group(1) for match in _IDL_INCLUDE.finditer(idl_text)}


def _full_text(root: str, extension: str, share_dirs: Sequence[Path]) -> str:
    """rosbag2's concatenation: the root text, then each dependency, depth first, in sorted order
    within each level, each one once, preceded by a newline, the separator and `MSG:`/`IDL:`."""
    label = "MSG" if extension == ".msg" else "IDL"
    seen: set[str] = set()
    texts: dict[str, str] = {}

    def text_of(type_name: str) -> str:
        if type_name not in texts:
            path = _find_interface_file(type_name, extension, share_dirs)
            texts[type_name] = path.read_text(encoding="utf-8")
        return texts[type_name]

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise BagWriterError(f"nested types of {root} go deeper than {_MAX_DEFINITION_DEPTH}")
        text = text_of(type_name)
        if extension == ".msg":
            dependencies = msg_dependencies(text, split_type_name(type_name)[0])
        else:
            dependencies = idl_dependencies(text)
        result = text
        for dependency in sorted(dependencies):
            if dependency not in seen:
                seen.add(dependency)
                result += f"\n{DEFINITION_SEPARATOR}\n{label}: {dependency}\n"
                result += append(dependency, depth - 1)
        return result

    text = append(root, _MAX_DEFINITION_DEPTH)
    if extension == ".idl":
        text = f"{DEFINITION_SEPARATOR}\n{label}: {root}\n" + text
    return text


def message_definition(type_name: str, share_dirs: Sequence[Path] | None = None) -> MessageDefinition:
    """The complete definition of `type_name` (`pkg/msg/Type`) from the installed interface files.

    `.msg` files first (schema encoding `ros2msg`), `.idl` files when some .msg is missing
    (`ros2idl`), and encoding `unknown` with empty text when neither is found, as rosbag2 does.
    """
    split_type_name(type_name)  # refuses a malformed name before any search
    dirs = interface_share_dirs() if share_dirs is None else list(share_dirs)
    try:
        return MessageDefinition(type_name, "ros2msg", _full_text(type_name, ".msg", dirs))
    except _DefinitionNotFound:
        pass
    try:
        return MessageDefinition(type_name, "ros2idl", _full_text(type_name, ".idl", dirs))
    except _DefinitionNotFound as missing:
        return MessageDefinition(type_name, "unknown", "", missing=str(missing))


def type_description_hash(type_name: str, share_dirs: Sequence[Path] | None = None) -> str:
    """The RIHS01 type hash of `type_name`, read from the `.json` type description that rosidl
    installs next to the .msg file (the hash the ROS graph reports); "" when there is none."""
    dirs = interface_share_dirs() if share_dirs is None else list(share_dirs)
    package, namespace, name = split_type_name(type_name)
    full_name = f"{package}/{namespace}/{name}"
    try:
        path = _find_interface_file(full_name, ".json", dirs)
        description = json.loads(path.read_text(encoding="utf-8"))
    except (_DefinitionNotFound, OSError, ValueError):
        return ""
    for entry in description.get("type_hashes", []):
        if entry.get("type_name") == full_name:
            return str(entry.get("hash_string", ""))
    return ""



# ---------------------------------------------------------------------------------------------
# Offered QoS profiles


@dataclass(frozen=True)
class QosOffer:
    """One publisher's offered QoS, with rosbag2's policy names; durations in nanoseconds.

    The ROS graph reports history `unknown` and depth 0 for remote publishers.
    """

    reliability: str
    durability: str
    history: str = "unknown"
    depth: int = 0
    deadline_ns: int = INFINITE_DURATION_NS
    lifespan_ns: int = INFINITE_DURATION_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_DURATION_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self):
        for policy, value, allowed in (
            ("history", self.history, HISTORY_NAMES),
            ("reliability", self.reliability, RELIABILITY_NAMES),
            ("durability", self.durability, DURABILITY_NAMES),
            ("liveliness", self.liveliness, LIVELINESS_NAMES),
        ):
            if value not in allowed:
                raise ValueError(f"QoS {policy} {value!r} is not one of {', '.join(allowed)}")
        for name in ("depth", "deadline_ns", "lifespan_ns", "liveliness_lease_duration_ns"):
            if getattr(self, name) < 0:
                raise ValueError(f"QoS {name} = {getattr(self, name)} is negative")


def _duration_lines(name: str, nanoseconds: int) -> list[str]:
    seconds, remainder = divmod(nanoseconds, 1_000_000_000)
    return [f"  {name}:", f"    sec: {seconds}", f"    nsec: {remainder}"]


def serialize_offered_qos_profiles(offers: Iterable[QosOffer]) -> str:
    """The `offered_qos_profiles` string of rosbag2 metadata version 9 (YAML::Dump of the list).

    Written line by line rather than with a YAML library so the text is the one rosbag2 writes
    (block style, this key order, no trailing newline); an empty list is `[]`, as in rosbag2.
    """
    entries = []
    for offer in offers:
        lines = [
            f"- history: {offer.history}",
            f"  depth: {offer.depth}",
            f"  reliability: {offer.reliability}",
            f"  durability: {offer.durability}",
            *_duration_lines("deadline", offer.deadline_ns),
            *_duration_lines("lifespan", offer.lifespan_ns),
            f"  liveliness: {offer.liveliness}",
            *_duration_lines("liveliness_lease_duration", offer.liveliness_lease_duration_ns),
            f"  avoid_ros_namespace_conventions: {str(offer.avoid_ros_namespace_conventions).lower()}",
        ]
        entries.append("\n".join(lines))
    return "\n".join(entries) if entries else "[]"


# ---------------------------------------------------------------------------------------------
# metadata.yaml


@dataclass
class TopicRecord:
    """What the bag knows of one topic; `message_count` grows as messages are written."""

    name: str
    type_name: str
    offered_qos_profiles: str
    type_description_hash: str
    channel_id: int
    message_count: int = 0


def default_bag_name(now: datetime) -> str:
    """`rosbag2_YYYY_MM_DD-HH_MM_SS`, the folder name `ros2 bag record` picks (local time)."""
    return now.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


def bag_metadata(
    *,
    relative_file_path: str,
    topics: Sequence[TopicRecord],
    starting_time_ns: int,
    duration_ns: int,
) -> dict:
    """The bag metadata of rosbag2 version 9, keys in the order rosbag2 writes them.

    `starting_time_ns` is the earliest log time [ns] (NO_MESSAGE_START_NS for an empty bag) and
    `duration_ns` the span to the latest one [ns].
    """
    message_count = sum(topic.message_count for topic in topics)
    return {
        "version": ROSBAG2_METADATA_VERSION,
        "storage_identifier": STORAGE_IDENTIFIER,
        "duration": {"nanoseconds": duration_ns},
        "starting_time": {"nanoseconds_since_epoch": starting_time_ns},
        "message_count": message_count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": topic.name,
                    "type": topic.type_name,
                    "serialization_format": SERIALIZATION_FORMAT,
                    "offered_qos_profiles": topic.offered_qos_profiles,
                    "type_description_hash": topic.type_description_hash,
                },
                "message_count": topic.message_count,
            }
            for topic in topics
        ],
        # MCAP compresses chunks inside the file: rosbag2 then leaves both empty.
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [relative_file_path],
        "files": [
            {
                "path": relative_file_path,
                "starting_time": {"nanoseconds_since_epoch": starting_time_ns},
                "duration": {"nanoseconds": duration_ns},
                "message_count": message_count,
            }
        ],
        "custom_data": None,  # yaml-cpp writes an empty map as `~`
        "ros_distro": ROS_DISTRO,
    }


class _MetadataDumper(yaml.SafeDumper):
    """Writes strings with line breaks or nothing in them double-quoted, as yaml-cpp does, so
    `offered_qos_profiles` stays one escaped line that every YAML reader parses the same way."""


def _represent_str(dumper: yaml.SafeDumper, value: str):
    style = '"' if (value == "" or "\n" in value) else None
    return dumper.represent_scalar("tag:yaml.org,2002:str", value, style=style)


def _represent_none(dumper: yaml.SafeDumper, _value):
    return dumper.represent_scalar("tag:yaml.org,2002:null", "~")


_MetadataDumper.add_representer(str, _represent_str)
_MetadataDumper.add_representer(type(None), _represent_none)


def metadata_yaml(metadata: dict, *, wrapped: bool = True) -> str:
    """YAML text of `metadata`: under `rosbag2_bagfile_information` for metadata.yaml, bare for
    the MCAP `rosbag2` metadata record."""
    document = {"rosbag2_bagfile_information": metadata} if wrapped else metadata
    return yaml.dump(document, Dumper=_MetadataDumper, sort_keys=False, width=float("inf"),
                     default_flow_style=False, allow_unicode=True)
