"""Read ROS 2 parameter files (`--params-file` YAML) without ROS.

The files under config/ are ordinary ROS parameter files, so the same file configures a node
(`--params-file config/controller.yaml`) and the offline study. This reads the section of one
node: `<node name>: ros__parameters: {...}`, merged over the wildcard section `/**` as rcl does.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import BinaryIO

import yaml

from rbf_controller.core.validation import ConfigError, refuse_unknown_keys


# [bytes] the largest configuration file read (config/'s are a few KiB): a larger one, or one
# without end (/dev/zero, a FIFO fed forever), is refused after this many bytes, not read whole.
CONFIG_FILE_MAX_BYTES = 4 * 2**20
# libyaml's parser when PyYAML has it (fast; nesting capped at 1000 levels), else PyYAML's own.
YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class YamlRefused(Exception):
    """A YAML file `load_bounded_yaml` refused; the reason in one line, without the file's name
    (each reader names the file its own way)."""


def load_bounded_yaml(stream: BinaryIO, max_bytes: int, kind: str) -> object:
    """The YAML document in `stream` (None if empty), read with bounded memory and time; `kind`
    names what the file should be in a refusal ("a configuration file").

    Refused (YamlRefused, one line): more than `max_bytes` (only that many and one are read, so
    /dev/zero costs `max_bytes`, not the machine), text that is not UTF-8, YAML anchors or
    aliases (a "billion laughs" file of a few hundred bytes expands to gigabytes when its values
    are walked; they are found by the parser's events, before anything is built), invalid YAML
    (with its line and column), and values the safe loader's constructors refuse (int('9' *
    5000), bad !!binary). An OSError of the read is left to the caller, which names the file.
    """
    raw = stream.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise YamlRefused(f"larger than {max_bytes // 2**20} MiB, not {kind} (those are a few KiB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise YamlRefused(f"not UTF-8 text (byte 0x{raw[error.start]:02x} at offset {error.start}), "
                          f"not {kind}") from None
    try:
        # An anchor or alias needs a literal & or *, so text without either needs no event pass.
        if "&" in text or "*" in text:
            for event in yaml.parse(text, Loader=YAML_LOADER):
                if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                    mark = event.start_mark
                    raise YamlRefused(f"line {mark.line + 1}, column {mark.column + 1}: YAML anchors and aliases "
                                      f"are refused (they can expand a small file to gigabytes)")
        return yaml.load(text, Loader=YAML_LOADER)
    except YamlRefused:
        raise
    except yaml.YAMLError as error:
        raise YamlRefused(f"not valid YAML: {yaml_problem(error)}") from None
    except Exception as error:  # the constructors' own errors: int('9' * 5000), bad !!binary, ...
        raise YamlRefused(f"not {kind} ({type(error).__name__}: {_one_line(error)[:200]})") from None


def yaml_problem(error: yaml.YAMLError) -> str:
    """A YAML error in one line, with its line and column (PyYAML's own text spans several)."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None)
    if mark is None or problem is None:
        return _one_line(error)
    context = getattr(error, "context", None)
    return f"line {mark.line + 1}, column {mark.column + 1}: {_one_line(problem)}" + (
        f" ({_one_line(context)})" if context else "")


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def read_yaml(path: str | Path, kind: str):
    """The YAML document in the file at `path` (None if it is empty); ConfigError in one line,
    naming the `kind` of file ("parameter file") and the path, if it cannot be read or is refused
    by `load_bounded_yaml` (over CONFIG_FILE_MAX_BYTES, not UTF-8, YAML anchors or aliases,
    invalid YAML)."""
    try:
        with open(path, "rb") as stream:
            return load_bounded_yaml(stream, CONFIG_FILE_MAX_BYTES, "a configuration file")
    except OSError as error:
        raise ConfigError(f"cannot read {kind} {path}: {error.strerror or error}") from None
    except YamlRefused as refusal:
        raise ConfigError(f"{kind} {path}: {refusal}") from None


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
