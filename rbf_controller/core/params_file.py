"""Read ROS 2 parameter files (`--params-file` YAML) without ROS.

The files under config/ are ordinary ROS parameter files, so the same file configures a node
(`--params-file config/controller.yaml`) and the offline study. This reads the section of one
node: `<node name>: ros__parameters: {...}`, merged over the wildcard section `/**` as rcl does.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import yaml

from rbf_controller.core.validation import ConfigError, refuse_unknown_keys


# [bytes] the largest configuration file read (config/'s are a few KiB): a larger one, or one
# without end (/dev/zero, a FIFO fed forever), is refused after this many bytes, not read whole.
CONFIG_FILE_MAX_BYTES = 4 * 2**20


def read_yaml(path: str | Path, kind: str):
    """The YAML document in the file at `path` (None if it is empty); ConfigError in one line,
    naming the `kind` of file ("parameter file") and the path, if it cannot be read or parsed, is
    not UTF-8 text, or holds more than CONFIG_FILE_MAX_BYTES (only that many bytes and one are
    read, so /dev/zero costs 4 MiB, not the machine)."""
    try:
        with open(path, "rb") as stream:
            raw = stream.read(CONFIG_FILE_MAX_BYTES + 1)
    except OSError as error:
        raise ConfigError(f"cannot read {kind} {path}: {error.strerror}") from None
    if len(raw) > CONFIG_FILE_MAX_BYTES:
        raise ConfigError(f"{kind} {path} is larger than {CONFIG_FILE_MAX_BYTES // 2**20} MiB, not a configuration "
                          f"file (those are a few KiB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ConfigError(f"{kind} {path} is not UTF-8 text (byte 0x{raw[error.start]:02x} at offset "
                          f"{error.start})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ConfigError(f"{kind} {path} is not valid YAML: {' '.join(str(error).split())}") from None


def node_parameters(path: str | Path, node_name: str) -> dict:
    """The parameters the file gives node `node_name` (a plain dict; {} if it names none)."""
    document = read_yaml(path, "parameter file") or {}
    if not isinstance(document, dict):
        raise ConfigError(f"parameter file {path} must map node names to ros__parameters")
    merged: dict = {}
    for key in ("/**", node_name, "/" + node_name.lstrip("/")):
        section = document.get(key)
        if isinstance(section, dict):
            merged.update(_flatten(section.get("ros__parameters") or {}))
    return merged


def complete_config(config_type, values: dict, section: str):
    """`config_type(**values)` for a config with no defaults: every field given, no other key
    (named in the refusal as `section`'s parameters)."""
    names = [f.name for f in fields(config_type)]
    refuse_unknown_keys(section, values, names)
    missing = [name for name in names if name not in values]
    if missing:
        raise ConfigError(f"{section}: missing parameter(s) {', '.join(missing)}")
    return config_type(**values)


def _flatten(parameters: dict, prefix: str = "") -> dict:
    """Nested YAML maps become dotted names, as ROS declares them: {a: {b: 1}} -> {"a.b": 1}."""
    flat = {}
    for key, value in parameters.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat
