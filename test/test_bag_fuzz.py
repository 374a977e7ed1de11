"""Damaged and hostile bag files: the reader reads them or refuses them in one line, in bounded
time and memory; `metrics` exits 0, or 2 (3: nothing readable) with one line on stderr.

Seeds are real bags: ours (controller state, chunks compressed with zstd, lz4 or not at all,
and unchunked), raw robot bags (JointState, JointTrajectory, PWM; payloads compressed per
message) and the rosbag2 fixtures (`ros2 bag record`). They are mutated at random (bit flips,
truncations, random spans, zero runs) and with knowledge of the MCAP structure (record lengths
and chunk size fields overwritten with huge values, records shuffled, duplicated, dropped,
spliced from another bag), and their metadata.yaml in every way listed in `bags.layout`'s
"Hostile files" (not UTF-8, wrong types, anchors and aliases, syntax errors).

Each case must either read, with consistent results, or raise the reader's BagError with a
one-line message: any other exception fails. The random campaign runs in a child process under
RLIMIT_AS (memory that followed a declared size would fail to allocate there), each case timed.
`python test/test_bag_fuzz.py --cases N` runs a campaign by hand (benchmarks/metrics_hostile.py
runs 10^4); hypothesis drives the structure-aware mutations in-process.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import test_bag_reader as state_bags  # noqa: E402
from conftest import FIXTURES  # noqa: E402
from mcap.writer import CompressionType  # noqa: E402
from mcap.writer import Writer as McapWriter  # noqa: E402

from rbf_controller.bags.compression import MAX_CHUNK_BYTES  # noqa: E402
from rbf_controller.bags.layout import METADATA_MAX_BYTES  # noqa: E402
from rbf_controller.bags.reader import (  # noqa: E402
    LOSS_BOUND_METADATA,
    BagError,
    NothingReadable,
    read_controller_state,
    read_raw_trial,
    topics,
)

METRICS_EXECUTABLE = Path(sys.executable).parent / "metrics"
CASE_SECONDS = 2.0  # [s] the longest one small mutated bag may take to read or refuse
# [bytes] address space the campaign's child may use: its interpreter, numpy and the seeds
# take about 1 GiB of it; a read that allocated by a declared size (2^63, or a 2 GB chunk in a
# 40 KB file) would fail here with MemoryError.
CHILD_ADDRESS_SPACE = 3 * 2**30
PEAK_RSS_LIMIT_MIB = 512  # resident memory the campaign's child may reach [MiB]
MAGIC = b"\x89MCAP0\r\n"
HEAD = struct.Struct("<BQ")
HUGE_LENGTHS = (2**64 - 1, 2**63, 2**62 + 17, 2**32, 2**31, 2 * 10**9, 10**9)
STATE_TOPIC, RAW_STATE, RAW_REFERENCE, RAW_PWM = "/controller_state", "/qarm/joint_states", "/reference", "/qarm/joint_pwm_cmd"


# --------------------------------------------------------------------------------------------
# Seeds: real bags, as bytes, with the read that goes with them


def _state_seed(folder: Path, name: str, **options) -> bytes:
    rows = state_bags.as_rows([state_bags.smooth_trial(0.4)])
    return state_bags.write_state_mcap(folder / f"{name}.mcap", rows, chunk_size=4096, **options).read_bytes()


def _raw_seed(folder: Path, name: str, **options) -> bytes:
    import test_raw_bags as raw_bags

    trial = raw_bags.vendor_trial(duration=0.2)
    bag = raw_bags.write_raw_bag(folder / name, raw_bags.trial_messages(trial), metadata=False, **options)
    return (bag / f"{name}_0.mcap").read_bytes()


class Seeds(dict):
    """{name: (bytes of one .mcap file, how to read it: "state" or "raw")}; a short repr, for
    hypothesis' reports."""

    def __repr__(self) -> str:
        return f"Seeds({', '.join(self)})"


def make_seeds(folder: Path) -> Seeds:
    """The seed bags, written into `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    seeds = Seeds({
        "state_zstd": (_state_seed(folder, "zstd"), "state"),
        "state_lz4": (_state_seed(folder, "lz4", compression="lz4"), "state"),
        "state_plain": (_state_seed(folder, "plain", compression="none"), "state"),
        "state_unchunked": (_state_seed(folder, "unchunked", compression="none", chunked=False), "state"),
        "raw_zstd_messages": (_raw_seed(folder, "raw_zstd", message_compression="zstd",
                                        chunk_compression="none"), "raw"),
        "raw_lz4_messages": (_raw_seed(folder, "raw_lz4", message_compression="lz4", chunk_compression="none"), "raw"),
        "raw_zstd_chunks": (_raw_seed(folder, "raw_chunks"), "raw"),
        "talker": ((FIXTURES / "talker" / "talker.mcap").read_bytes(), "state"),
        "cdr_test": ((FIXTURES / "cdr_test" / "cdr_test_0.mcap").read_bytes(), "state"),
    })
    return seeds


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of a well-formed file, in order."""
    found, position = [], len(MAGIC)
    while position + 9 <= len(data) - len(MAGIC):
        opcode, length = HEAD.unpack_from(data, position)
        if position + 9 + length > len(data):  # an earlier mutation broke it: what there is
            break
        found.append((position, opcode, length))
        position += 9 + length
    return found


def inner_records(data: bytes) -> list[tuple[int, int, int]]:
    """(file offset, opcode, length) of the records inside the uncompressed chunks of `data`."""
    found = []
    for position, opcode, length in records(data):
        if opcode != 0x06:
            continue
        body = position + 9
        (compression_length,) = struct.unpack_from("<I", data, body + 28)
        if compression_length:
            continue
        start = body + 32 + compression_length + 8
        inner, end = start, body + length
        while inner + 9 <= end:
            inner_opcode, inner_length = HEAD.unpack_from(data, inner)
            found.append((inner, inner_opcode, inner_length))
            inner += 9 + inner_length
    return found


# --------------------------------------------------------------------------------------------
# Mutations: (seed bytes, all seeds, rng) -> mutated bytes


def flip_bits(data: bytes, seeds, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        bit = rng.randrange(8 * len(out))
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def truncate(data: bytes, seeds, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data))]


def overwrite_span(data: bytes, seeds, rng: random.Random) -> bytes:
    out = bytearray(data)
    start = rng.randrange(len(out))
    span = rng.randint(1, 64)
    out[start : start + span] = rng.randbytes(span)[: len(out) - start]
    return bytes(out)


def insert_zeros(data: bytes, seeds, rng: random.Random) -> bytes:
    where = rng.randrange(len(MAGIC), len(data))
    zeros = bytes(rng.choice((1, 9, 512, 4096, 65536)))
    if rng.random() < 0.5:
        return data[:where] + zeros + data[where:]
    return data[:where] + zeros + data[where + len(zeros):]


def _huge_or_near(rng: random.Random, reasonable: int) -> int:
    return rng.choice((*HUGE_LENGTHS, 0, 1, reasonable + 1, max(reasonable - 1, 0), rng.getrandbits(64)))


def overwrite_record_length(data: bytes, seeds, rng: random.Random) -> bytes:
    candidates = records(data) + inner_records(data)
    if not candidates:
        return flip_bits(data, seeds, rng)
    position, _, length = rng.choice(candidates)
    out = bytearray(data)
    struct.pack_into("<Q", out, position + 1, _huge_or_near(rng, length) % 2**64)
    return bytes(out)


def overwrite_chunk_field(data: bytes, seeds, rng: random.Random) -> bytes:
    """A chunk's uncompressed size, records length, compression string length or times."""
    chunks = [record for record in records(data) if record[1] == 0x06]
    if not chunks:
        return overwrite_record_length(data, seeds, rng)
    position, _, length = rng.choice(chunks)
    body = position + 9
    out = bytearray(data)
    (compression_length,) = struct.unpack_from("<I", data, body + 28)
    field = rng.choice(("start", "end", "uncompressed", "compression", "records"))
    if field == "compression":
        struct.pack_into("<I", out, body + 28, rng.choice((2**32 - 1, 2**31, length, compression_length + 1)))
    else:
        offset = {"start": 0, "end": 8, "uncompressed": 16, "records": 32 + compression_length}[field]
        (current,) = struct.unpack_from("<Q", data, body + offset)
        struct.pack_into("<Q", out, body + offset, _huge_or_near(rng, current) % 2**64)
    return bytes(out)


def overwrite_opcode(data: bytes, seeds, rng: random.Random) -> bytes:
    candidates = records(data) + inner_records(data)
    position, _, _ = rng.choice(candidates)
    out = bytearray(data)
    out[position] = rng.choice((0x00, 0x10, 0x11, 0x7F, 0x80, 0xFF, rng.randrange(256)))
    return bytes(out)


def _data_records(data: bytes) -> tuple[list[tuple[int, int, int]], int]:
    """The records between the header and DataEnd, and where DataEnd starts."""
    found = records(data)
    end = next((position for position, opcode, _ in found if opcode == 0x0F), len(data))
    return [record for record in found[1:] if record[0] < end], end


def shuffle_records(data: bytes, seeds, rng: random.Random) -> bytes:
    middle, end = _data_records(data)
    if len(middle) < 2:
        return truncate(data, seeds, rng)
    pieces = [data[position : position + 9 + length] for position, _, length in middle]
    rng.shuffle(pieces)
    return data[: middle[0][0]] + b"".join(pieces) + data[end:]


def duplicate_or_drop_record(data: bytes, seeds, rng: random.Random) -> bytes:
    middle, _ = _data_records(data)
    if not middle:
        return truncate(data, seeds, rng)
    position, _, length = rng.choice(middle)
    record = data[position : position + 9 + length]
    if rng.random() < 0.5:
        return data[:position] + record * rng.randint(2, 12) + data[position + 9 + length:]
    return data[:position] + data[position + 9 + length:]


def splice(data: bytes, seeds, rng: random.Random) -> bytes:
    other = rng.choice(seeds)
    cut, other_cut = rng.randrange(len(data)), rng.randrange(len(other))
    return data[:cut] + other[other_cut:]


def mutate(name: str, data: bytes, seeds: list[bytes], rng: random.Random) -> bytes:
    """MUTATIONS[name] of data; bit flips where an earlier mutation left no structure to use."""
    try:
        return MUTATIONS[name](data, seeds, rng)
    except (struct.error, IndexError, ValueError):
        return flip_bits(data, seeds, rng)


MUTATIONS: dict[str, Callable[[bytes, list[bytes], random.Random], bytes]] = {
    "flip_bits": flip_bits,
    "truncate": truncate,
    "overwrite_span": overwrite_span,
    "insert_zeros": insert_zeros,
    "record_length": overwrite_record_length,
    "chunk_field": overwrite_chunk_field,
    "opcode": overwrite_opcode,
    "shuffle_records": shuffle_records,
    "duplicate_or_drop_record": duplicate_or_drop_record,
    "splice": splice,
}


# --------------------------------------------------------------------------------------------
# metadata.yaml mutations: (valid metadata text, rng) -> bytes

FIELD_VALUES = (5, -1, 2.5, True, None, [], {}, ["a", 1], {"a": 1}, "x" * 5000, "", "\x00", [None],
                [["nested"]], 10**30)


def _metadata_document(file_name: str) -> dict:
    return {"rosbag2_bagfile_information": {
        "version": 9, "storage_identifier": "mcap", "compression_format": "", "compression_mode": "",
        "relative_file_paths": [file_name], "files": [{"path": file_name}], "message_count": 1}}


def metadata_wrong_type(text: str, rng: random.Random) -> bytes:
    document = yaml.safe_load(text)
    info = document["rosbag2_bagfile_information"]
    where = rng.choice(("info", "document", *info, "list item"))
    value = rng.choice(FIELD_VALUES)
    if where == "document":
        document = value
    elif where == "info":
        document["rosbag2_bagfile_information"] = value
    elif where == "list item":
        info["relative_file_paths"] = [value]
    else:
        info[where] = value
    return yaml.safe_dump(document).encode()


def metadata_not_utf8(text: str, rng: random.Random) -> bytes:
    raw = bytearray(text.encode())
    raw.insert(rng.randrange(len(raw)), rng.choice((0xFF, 0xFE, 0xC0, 0x80, 0xED)))
    return bytes(raw)


def metadata_alias(text: str, rng: random.Random) -> bytes:
    laughs = ['lol0: &lol0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for level in range(1, rng.randint(2, 12)):
        laughs.append(f"lol{level}: &lol{level} [" + ", ".join([f"*lol{level - 1}"] * 10) + "]")
    field = rng.choice(("compression_format", "relative_file_paths", "storage_identifier", "compression_mode"))
    return ("\n".join(laughs) + f"\nrosbag2_bagfile_information:\n  {field}: *lol{len(laughs) - 1}\n").encode()


def metadata_syntax(text: str, rng: random.Random) -> bytes:
    where = rng.randrange(len(text))
    return (text[:where] + rng.choice(("[", "{", ": :", "\t", "'", '"', "- ", "%", "!!", "@", "`")) + text[where:]).encode()


def metadata_bytes(text: str, rng: random.Random) -> bytes:
    return flip_bits(text.encode(), [], rng) if rng.random() < 0.7 else text.encode()[: rng.randrange(len(text))]


def metadata_oddities(text: str, rng: random.Random) -> bytes:
    return rng.choice((
        b"", b"\x00" * 1000, b"---\n...\n", b"[" * 5000, b"- " * 5000 + b"x", b"a: !!binary '&&&'",
        b"a: !!python/object:os.system ls", b"a: 1" + b"9" * 6000, b"a: !!timestamp 2001-99-99",
        b"rosbag2_bagfile_information: {relative_file_paths: [" + b"a.mcap, " * 20000 + b"]}",
        b"rosbag2_bagfile_information: {relative_file_paths: ['" + b"../" * 2000 + b"']}",
        b"? [a, b]\n: c\n", b"{[1]: 2}", b"rosbag2_bagfile_information:\n  relative_file_paths: ['/dev/zero']",
        b"\xef\xbb\xbfrosbag2_bagfile_information: {}", "rosbag2_bagfile_information: {version: \u2028}".encode(),
    ))


METADATA_MUTATIONS = {
    "wrong_type": metadata_wrong_type,
    "not_utf8": metadata_not_utf8,
    "alias": metadata_alias,
    "syntax": metadata_syntax,
    "bytes": metadata_bytes,
    "oddities": metadata_oddities,
}


# --------------------------------------------------------------------------------------------
# One case: read, or refuse in one line


def read_bag(path: Path, reading: str) -> str:
    """Read the bag at `path` as `reading` says; "read" or the BagError's class name.

    Raises AssertionError on a message of more than one line or inconsistent results; any
    exception other than BagError passes through (a failure).
    """
    try:
        topics(path)
        if reading == "raw":
            series = read_raw_trial(path, state_topic=RAW_STATE, reference_topic=RAW_REFERENCE, pwm_topic=RAW_PWM)
        else:
            series = read_controller_state(path)
    except BagError as error:
        message = str(error)
        assert message and message.isprintable(), f"not one printable line: {message!r}"
        return type(error).__name__
    assert all(column.shape == (len(series),) and column.dtype == np.float64 for column in series.arrays.values())
    assert set(series.origin.truncated_files) == set(series.origin.unclosed_files) == set(series.origin.lost_bytes)
    for file, unclosed in series.origin.unclosed_files.items():
        assert 0 <= unclosed.partial_bytes <= unclosed.size
    return "read"


def run_case(folder: Path, data: bytes, reading: str, metadata: bytes | None = None) -> tuple[str, float]:
    """Write the case into `folder` (a bag folder when `metadata` is given) and read it:
    (outcome, seconds)."""
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.iterdir():
        stale.unlink()
    (folder / "case_0.mcap").write_bytes(data)
    if metadata is not None:
        (folder / "metadata.yaml").write_bytes(metadata)
        path = folder
    else:
        path = folder / "case_0.mcap"
    started = time.perf_counter()
    outcome = read_bag(path, reading)
    return outcome, time.perf_counter() - started


def campaign(cases: int, seed: int, workdir: Path) -> dict:
    """`cases` seeded mutations (a tenth of them of metadata.yaml), each read once.

    Returns {"outcomes": {mutation: {outcome: count}}, "failures": [...], "slowest": [seconds,
    case], "cases": n}; a failure is an exception other than BagError, or a broken assertion.
    """
    seeds = make_seeds(workdir / "seeds")
    names = sorted(seeds)
    seed_bytes = [seeds[name][0] for name in names]
    metadata_text = yaml.safe_dump(_metadata_document("case_0.mcap"))
    rng = random.Random(seed)
    outcomes: dict[str, Counter] = {}
    failures, slowest = [], (0.0, "")
    for index in range(cases):
        name = names[index % len(names)]
        data, reading = seeds[name]
        case_rng = random.Random(rng.getrandbits(64))
        if index % 10 == 9:
            mutation = rng.choice(sorted(METADATA_MUTATIONS))
            metadata = METADATA_MUTATIONS[mutation](metadata_text, case_rng)
            label = f"metadata.{mutation}"
        else:
            mutation = rng.choice(sorted(MUTATIONS))
            data, metadata = mutate(mutation, data, seed_bytes, case_rng), None
            label = mutation
        case = f"case {index}: {label} of {name}"
        try:
            outcome, seconds = run_case(workdir / "case", data, reading, metadata)
        except Exception as error:  # a failure: recorded with what it was, the campaign goes on
            failures.append(f"{case}: {type(error).__name__}: {' '.join(str(error).split())[:300]}")
            continue
        outcomes.setdefault(label, Counter())[outcome] += 1
        if seconds > slowest[0]:
            slowest = (seconds, case)
    return {"cases": cases, "outcomes": {label: dict(counts) for label, counts in sorted(outcomes.items())},
            "failures": failures, "slowest": list(slowest),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _limit_address_space() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (CHILD_ADDRESS_SPACE, CHILD_ADDRESS_SPACE))


def run_campaign_in_child(cases: int, seed: int, timeout: float) -> dict:
    """The campaign in a fresh interpreter under RLIMIT_AS; its JSON report."""
    result = subprocess.run([sys.executable, __file__, "--cases", str(cases), "--seed", str(seed)],
                            capture_output=True, text=True, timeout=timeout, preexec_fn=_limit_address_space,
                            cwd=Path(__file__).resolve().parents[1])
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# The fuzz tests


def test_seeded_random_mutations_read_or_refuse_in_one_line_within_bounds():
    report = run_campaign_in_child(2500, seed=20240608, timeout=120)
    assert report["failures"] == []
    seconds, case = report["slowest"]
    assert seconds < CASE_SECONDS, f"slowest: {case} in {seconds:.2f} s"
    assert report["peak_rss_mib"] < PEAK_RSS_LIMIT_MIB
    outcomes = Counter()
    for counts in report["outcomes"].values():
        outcomes.update(counts)
    assert outcomes["read"] > 0 and outcomes["BagError"] > 0  # both kinds of case were made


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return make_seeds(tmp_path_factory.mktemp("seeds"))


@settings(max_examples=150, deadline=int(CASE_SECONDS * 1000), derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(name=st.sampled_from(["state_zstd", "state_plain", "state_lz4", "state_unchunked", "raw_zstd_messages",
                             "talker"]),
       mutations=st.lists(st.sampled_from(sorted(MUTATIONS)), min_size=1, max_size=3),
       mutation_seed=st.integers(0, 2**32 - 1))
def test_structure_aware_mutations_read_or_refuse_in_one_line(seeds, tmp_path, name, mutations, mutation_seed):
    data, reading = seeds[name]
    rng = random.Random(mutation_seed)
    seed_bytes = [seed for seed, _ in seeds.values()]
    for mutation in mutations:
        if len(data) <= len(MAGIC) + 1:
            break
        data = mutate(mutation, data, seed_bytes, rng)
    outcome, seconds = run_case(tmp_path / "case", data, reading)
    assert outcome in ("read", "BagError", "NothingReadable", "MissingTopic") and seconds < CASE_SECONDS


@settings(max_examples=100, deadline=int(CASE_SECONDS * 1000), derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(document=st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(
        st.sampled_from(["rosbag2_bagfile_information", "storage_identifier", "compression_mode",
                         "compression_format", "relative_file_paths", "version", "files"]), children, max_size=5),
    max_leaves=20))
def test_any_metadata_document_reads_or_refuses_in_one_line(seeds, tmp_path, document):
    outcome, _ = run_case(tmp_path / "bag", seeds["state_zstd"][0], "state",
                          yaml.safe_dump(document, allow_unicode=True).encode())
    assert outcome in ("read", "BagError", "MissingTopic")


@settings(max_examples=100, deadline=int(CASE_SECONDS * 1000), derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.binary(max_size=2000) | st.text(max_size=400).map(str.encode))
def test_any_metadata_bytes_read_or_refuse_in_one_line(seeds, tmp_path, raw):
    outcome, _ = run_case(tmp_path / "bag", seeds["state_zstd"][0], "state", raw)
    assert outcome in ("read", "BagError", "MissingTopic")


def _metrics(*arguments, cwd: Path, timeout: float = 30) -> subprocess.CompletedProcess:
    # (--force: a case that reads leaves its tables for the next to overwrite)
    return subprocess.run([METRICS_EXECUTABLE, *map(str, arguments), "--out", cwd / "out", "--force"],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd, preexec_fn=_limit_address_space)


def _assert_refused_in_one_line(result: subprocess.CompletedProcess, *needles: str) -> str:
    assert result.returncode in (2, 3), (result.returncode, result.stderr)
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("metrics: "), result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""
    for needle in needles:
        assert needle in result.stderr, result.stderr
    return result.stderr


def test_the_metrics_executable_on_mutated_bags_exits_0_or_2_with_one_line(seeds, tmp_path):
    rng = random.Random(7)
    seed_bytes = [seed for seed, _ in seeds.values()]
    cases = []
    for index in range(24):
        name = ("state_zstd", "state_plain", "state_unchunked", "talker")[index % 4]
        folder = tmp_path / f"case{index}"
        folder.mkdir()
        mutation = sorted(MUTATIONS)[index % len(MUTATIONS)]
        (folder / "bag.mcap").write_bytes(mutate(mutation, seeds[name][0], seed_bytes, rng))
        cases.append((folder, mutation))
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda case: (_metrics(case[0] / "bag.mcap", cwd=case[0]), case[1]), cases))
    for result, mutation in results:
        if result.returncode == 0:
            assert "Traceback" not in result.stderr
            assert all(line.startswith(("metrics: warning:", "wrote ")) for line in result.stderr.splitlines())
        else:
            _assert_refused_in_one_line(result)


# --------------------------------------------------------------------------------------------
# Each listed case, explicitly


def _one_line_error(path, reading: str = "state") -> str:
    started = time.perf_counter()
    with pytest.raises(BagError) as caught:
        if reading == "topics":
            topics(path)
        else:
            read_controller_state(path)
    assert time.perf_counter() - started < 1.0
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_a_fifo_is_refused_without_being_opened(tmp_path):
    fifo = tmp_path / "bag.mcap"
    os.mkfifo(fifo)  # opening it for reading would block until a writer came
    assert "a FIFO (named pipe), not a bag file or folder" in _one_line_error(fifo)
    folder = tmp_path / "folder"
    folder.mkdir()
    os.mkfifo(folder / "metadata.yaml")
    assert "metadata.yaml: a FIFO (named pipe), not a regular file" in _one_line_error(folder)
    (folder / "metadata.yaml").unlink()
    os.mkfifo(folder / "folder_0.mcap")
    assert "folder_0.mcap: a FIFO (named pipe), where an MCAP file is expected" in _one_line_error(folder)
    _assert_refused_in_one_line(_metrics(fifo, cwd=tmp_path), "FIFO")


def test_a_device_a_socket_and_directories_where_files_belong_are_refused(tmp_path):
    assert "/dev/zero: a character device" in _one_line_error(Path("/dev/zero"))
    (tmp_path / "zero.mcap").symlink_to("/dev/zero")
    assert "a character device" in _one_line_error(tmp_path / "zero.mcap")
    listening = socket.socket(socket.AF_UNIX)
    try:
        listening.bind(str(tmp_path / "socket.mcap"))
        assert "a socket" in _one_line_error(tmp_path / "socket.mcap")
    finally:
        listening.close()
    bag = tmp_path / "bag"
    (bag / "metadata.yaml").mkdir(parents=True)
    assert "metadata.yaml: a directory, not a regular file" in _one_line_error(bag)
    assert "a directory, not a rosbag2 metadata file" in _one_line_error(bag / "metadata.yaml")
    (bag / "metadata.yaml").rmdir()
    (bag / "bag_0.mcap").mkdir()
    assert "bag_0.mcap: a directory, where an MCAP file is expected" in _one_line_error(bag)
    (bag / "metadata.yaml").write_text(yaml.safe_dump(_metadata_document("bag_0.mcap")))
    assert "lists 'bag_0.mcap', which is a directory, not a file" in _one_line_error(bag)
    (bag / "metadata.yaml").write_text(yaml.safe_dump(_metadata_document("/dev/zero")))
    assert "lists '/dev/zero', which is a character device, not a file" in _one_line_error(bag)
    _assert_refused_in_one_line(_metrics("/dev/zero", cwd=tmp_path), "character device")


def test_a_file_that_fails_to_read_is_refused_in_one_line(tmp_path):
    # /proc/self/mem is a regular file that opens and then fails every read (EIO)
    assert "/proc/self/mem: cannot read: Input/output error" in _one_line_error(Path("/proc/self/mem"))
    assert "cannot read: Input/output error" in _one_line_error(Path("/proc/self/mem"), "topics")
    _assert_refused_in_one_line(_metrics("/proc/self/mem", cwd=tmp_path), "/proc/self/mem: cannot read")
    (tmp_path / "mem.mcap").symlink_to("/proc/self/mem")
    _assert_refused_in_one_line(_metrics(tmp_path / "mem.mcap", cwd=tmp_path), "mem.mcap: cannot read")


# Runs `metrics` without the capabilities that let root read what its permissions forbid, so
# the permission checks apply as they do for any user (unprivileged, setpriv is not needed).
_WITHOUT_OVERRIDE = (["setpriv", "--bounding-set=-dac_override,-dac_read_search"]
                     if os.geteuid() == 0 and shutil.which("setpriv") else [])


@pytest.mark.skipif(os.geteuid() == 0 and not _WITHOUT_OVERRIDE, reason="root without setpriv reads everything")
@pytest.mark.parametrize("mode", [0o000, 0o311], ids=["no_access", "no_listing"])
def test_a_folder_or_file_without_permission_is_refused_in_one_line(tmp_path, seeds, mode):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.mcap").write_bytes(next(iter(seeds.values()))[0])
    out = tmp_path / "out"
    try:
        bag.chmod(mode)  # 0o311: the folder can be entered but not listed
        result = subprocess.run([*_WITHOUT_OVERRIDE, METRICS_EXECUTABLE, str(bag), "--out", str(out)],
                                capture_output=True, text=True, timeout=30, cwd=tmp_path)
        _assert_refused_in_one_line(result, "Permission denied", str(bag))
        bag.chmod(0o755)
        (bag / "bag_0.mcap").chmod(0o000)
        result = subprocess.run([*_WITHOUT_OVERRIDE, METRICS_EXECUTABLE, str(bag / "bag_0.mcap"), "--out", str(out)],
                                capture_output=True, text=True, timeout=30, cwd=tmp_path)
        _assert_refused_in_one_line(result, "bag_0.mcap: cannot read: Permission denied")
    finally:
        bag.chmod(0o755)
        (bag / "bag_0.mcap").chmod(0o644)


def test_zero_filled_files_are_refused_at_once_even_10_gib_sparse_ones(tmp_path):
    sparse = tmp_path / "sparse.mcap"
    subprocess.run(["truncate", "-s", "10G", sparse], check=True)
    assert "starts with zero bytes" in _one_line_error(sparse)
    with open(tmp_path / "magic_then_zeros.mcap", "wb") as stream:  # the magic, then 10 GiB of zero records
        stream.write(MAGIC)
        stream.truncate(10 * 2**30)
    assert "opcode 0x00" in _one_line_error(tmp_path / "magic_then_zeros.mcap")
    assert "opcode 0x00" in _one_line_error(tmp_path / "magic_then_zeros.mcap", "topics")
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.mcap").write_bytes(MAGIC)
    with open(bag / "metadata.yaml", "wb") as stream:
        stream.truncate(10 * 2**30)
    assert f"larger than {METADATA_MAX_BYTES // 2**20} MiB" in _one_line_error(bag)
    started = time.perf_counter()
    _assert_refused_in_one_line(_metrics(tmp_path / "magic_then_zeros.mcap", cwd=tmp_path), "opcode 0x00")
    assert time.perf_counter() - started < 5.0  # interpreter start-up included


def first_chunk(data: bytes) -> int:
    return next(position for position, opcode, _ in records(data) if opcode == 0x06)


def test_a_chunk_declaring_2_gb_in_a_65_kb_file_is_refused_without_allocating_it(seeds, tmp_path):
    data = seeds["state_zstd"][0]
    assert len(data) < 65_000
    chunk = first_chunk(data)
    for offset, value, needle in ((16, 2 * 10**9, "declares 2000000000 bytes uncompressed"),
                                  (16, 500 * 2**20, "more than zstd can expand to"),
                                  (-8, 2 * 10**9, "record")):
        out = bytearray(data)
        struct.pack_into("<Q", out, chunk + 9 + offset if offset >= 0 else chunk + 1, value)
        path = tmp_path / f"chunk_{offset}_{value}.mcap"
        path.write_bytes(out)
        assert needle in _one_line_error(path)
        _assert_refused_in_one_line(_metrics(path, cwd=tmp_path), needle)


def test_a_zip_bomb_chunk_is_refused_after_its_declared_size_is_checked(tmp_path):
    import zstandard

    records_bytes = bytes(MAX_CHUNK_BYTES // 1024)  # 1 MiB of zero records, compressed to a few bytes
    compressed = zstandard.ZstdCompressor().compress(records_bytes)
    chunk = struct.pack("<QQQI", 0, 0, len(records_bytes), 0) + struct.pack("<I", 4) + b"zstd" \
        + struct.pack("<Q", len(compressed)) + compressed
    path = tmp_path / "bomb.mcap"
    path.write_bytes(MAGIC + HEAD.pack(0x01, 8) + bytes(8) + HEAD.pack(0x06, len(chunk)) + chunk)
    assert "opcode 0x00" in _one_line_error(path)


def test_floods_of_records_that_hold_no_message_are_refused_quickly(tmp_path):
    header = MAGIC + HEAD.pack(0x01, 8) + bytes(8)
    empty_chunk = struct.pack("<QQQI", 0, 0, 0, 0) + struct.pack("<I", 0) + struct.pack("<Q", 0)
    floods = {
        "unknown": HEAD.pack(0x7F, 0) * 10**6,
        "index": (HEAD.pack(0x07, 6) + bytes(6)) * 10**6,
        "empty_chunk": (HEAD.pack(0x06, len(empty_chunk)) + empty_chunk) * 200_000,
    }
    for name, flood in floods.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(header + flood)
        assert "records that hold no message" in _one_line_error(path), name


def test_what_files_hold_is_quoted_escaped_so_messages_stay_one_line(tmp_path):
    rows = state_bags.as_rows([state_bags.smooth_trial(0.1)])
    path = state_bags.write_state_mcap(tmp_path / "labels.mcap", rows, joints=("shoulder\njoint\x1b[2J\u2028x",))
    with pytest.raises(BagError) as caught:
        read_controller_state(path, joint="elbow")
    message = str(caught.value)
    assert message.isprintable() and "its joints: shoulder\\njoint\\x1b[2J\\u2028" in message


def test_a_damaged_summary_falls_back_to_a_full_pass_for_the_topics(seeds, tmp_path):
    data = bytearray(seeds["state_zstd"][0])
    footer = len(data) - len(MAGIC) - 9 - 20
    (summary_start,) = struct.unpack_from("<Q", data, footer + 9)
    struct.pack_into("<Q", data, summary_start + 1, 2**60)  # the summary's first record length
    path = tmp_path / "damaged_summary.mcap"
    path.write_bytes(data)
    assert topics(path) == {STATE_TOPIC: state_bags.STATE_TYPE, "/joint_pwm_cmd": state_bags.STATE_TYPE,
                            "/notes": "std_msgs/msg/String"}


def _bag_with_metadata(tmp_path: Path, seeds, text: bytes | str) -> Path:
    bag = tmp_path / "bag"
    bag.mkdir(exist_ok=True)
    (bag / "bag_0.mcap").write_bytes(seeds["state_zstd"][0])
    (bag / "metadata.yaml").write_bytes(text.encode() if isinstance(text, str) else text)
    return bag


def test_a_billion_laughs_metadata_is_refused_without_expanding(seeds, tmp_path):
    laughs = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    laughs += [f"{chr(98 + k)}: &{chr(98 + k)} [" + ", ".join([f"*{chr(97 + k)}"] * 9) + "]" for k in range(8)]
    text = "\n".join(laughs) + "\nrosbag2_bagfile_information:\n  compression_format: *i\n"  # 9^9 "lol"s
    bag = _bag_with_metadata(tmp_path, seeds, text)
    assert "line 1, column 4: YAML anchors and aliases are refused" in _one_line_error(bag)
    _assert_refused_in_one_line(_metrics(bag, cwd=tmp_path), "anchors and aliases")


def test_metadata_that_is_not_utf8_or_of_wrong_types_is_refused_in_one_line(seeds, tmp_path):
    bag = _bag_with_metadata(tmp_path, seeds, b"rosbag2_bagfile_information:\n  version: \xff9\n")
    assert "not UTF-8 text (byte 0xff at offset 40)" in _one_line_error(bag)
    _assert_refused_in_one_line(_metrics(bag, cwd=tmp_path), "not UTF-8")
    cases = {
        "[1, 2]": "not a rosbag2 metadata file (no rosbag2_bagfile_information mapping; the document is a list)",
        "rosbag2_bagfile_information: 5": "(an integer rosbag2_bagfile_information mapping",
        "rosbag2_bagfile_information: {relative_file_paths: 5}": "relative_file_paths is an integer, not a list",
        "rosbag2_bagfile_information: {relative_file_paths: [[a]]}": "relative_file_paths[0] is a list, not a string",
        "rosbag2_bagfile_information: {storage_identifier: [mcap]}": "storage_identifier is a list, not a string",
        "rosbag2_bagfile_information: {compression_mode: {a: 1}}": "compression_mode is a mapping, not a string",
        "rosbag2_bagfile_information: {compression_format: 3.5}": "compression_format is a number, not a string",
        'rosbag2_bagfile_information: {relative_file_paths: ["a\\0b"]}': "relative_file_paths[0] is 'a\\x00b'",
        "rosbag2_bagfile_information: {version: 1" + "9" * 5000 + "}": "not a rosbag2 metadata file (ValueError",
        "rosbag2_bagfile_information: {relative_file_paths: [bag_0.mcap, bag_0.mcap]}":
            "relative_file_paths lists 'bag_0.mcap' more than once",
        "a: !!binary A": "not valid YAML: line 1, column 4: failed to decode base64 data",
        "a: !!int x": "not a rosbag2 metadata file (ValueError: invalid literal for int()",
    }
    for text, needle in cases.items():
        _bag_with_metadata(tmp_path, seeds, text)
        assert needle in _one_line_error(bag), text


def test_a_yaml_syntax_error_is_one_line_with_its_line_and_column(seeds, tmp_path):
    bag = _bag_with_metadata(tmp_path, seeds, "rosbag2_bagfile_information:\n  version: [1, 2\n  other: {\n")
    message = _one_line_error(bag)
    assert "metadata.yaml: not valid YAML: line 3, column 8: did not find expected ',' or ']'" in message
    stderr = _assert_refused_in_one_line(_metrics(bag, cwd=tmp_path), "line 3, column 8")
    assert "Traceback" not in stderr


# --------------------------------------------------------------------------------------------
# A bag whose recorder was killed: what it says was lost


def recorder_like_file(path: Path, *, flush_interval: str | None, seconds: float = 2.0) -> bytes:
    """A controller-state file as our recorder writes it: its loss-bound metadata record at
    open (unless flush_interval is None), zstd chunks of about 8 KiB."""
    rows = state_bags.as_rows([state_bags.smooth_trial(seconds)])
    dims = state_bags.state_dims(("shoulder_joint",), state_bags.FIELDS)
    with open(path, "wb") as stream:
        writer = McapWriter(stream, chunk_size=8192, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="rbf_controller recorder (test)")
        if flush_interval is not None:
            writer.add_metadata(LOSS_BOUND_METADATA, {"flush_interval": flush_interval, "chunk_size": "8192"})
        schema = writer.register_schema(state_bags.STATE_TYPE, "ros2msg",
                                        state_bags.float64_multiarray_schema().encode())
        channel = writer.register_channel(STATE_TOPIC, "cdr", schema)
        for row in rows:
            log_time = int(round(row[0, 0] * 1e9))
            writer.add_message(channel, log_time, state_bags.encode_float64_multiarray(dims, 0, row.ravel().tolist()),
                               log_time)
        writer.finish()
    return path.read_bytes()


def killed_after_chunk(data: bytes, which: int) -> bytes:
    """The file cut after its `which`-th chunk (from 0) and that chunk's message indexes: what
    a SIGKILL leaves when the next chunk had not been written yet (a record boundary)."""
    top = records(data)
    chunk_index = [k for k, (_, opcode, _) in enumerate(top) if opcode == 0x06][which]
    last = chunk_index
    while top[last + 1][1] == 0x07:  # its message indexes
        last += 1
    position, _, length = top[last]
    return data[: position + 9 + length]


def test_a_killed_recorders_bag_states_the_flush_interval_bound_and_never_0_percent(tmp_path):
    data = recorder_like_file(tmp_path / "whole.mcap", flush_interval="0.5")
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(killed_after_chunk(data, 3))
    series = read_controller_state(killed)
    unclosed = series.origin.unclosed_files[killed]
    assert unclosed.partial_bytes == 0 and unclosed.flush_interval_s == 0.5 and unclosed.chunk_size_bytes == 8192
    assert unclosed.last_log_time_ns == int(round(series.stamp[-1] * 1e9))
    text = unclosed.describe()
    assert "was not closed" in text and "it ends after a complete record" in text
    assert "at most 0.5 s of messages before the end may be lost" in text and "cannot be counted" in text
    result = _metrics(killed, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    warning = [line for line in result.stderr.splitlines() if line.startswith("metrics: warning:")]
    assert len(warning) == 1 and "at most 0.5 s" in warning[0]
    assert "0 bytes" not in result.stderr and "0 %" not in result.stderr and "(0.0 %)" not in result.stderr

    cut = tmp_path / "cut_in_a_chunk.mcap"  # killed while a chunk was being written
    boundary = len(killed_after_chunk(data, 3))
    cut.write_bytes(data[: boundary + 100])
    unclosed = read_controller_state(cut).origin.unclosed_files[cut]
    assert unclosed.partial_bytes == 100 and "100 bytes of a partial record after it were dropped" in unclosed.describe()


def test_a_killed_bag_without_the_recorders_metadata_says_the_bound_is_unknown(tmp_path):
    data = recorder_like_file(tmp_path / "whole.mcap", flush_interval=None)
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(killed_after_chunk(data, 2))
    unclosed = read_controller_state(killed).origin.unclosed_files[killed]
    assert unclosed.flush_interval_s is None
    assert "how much is unknown: up to one chunk" in unclosed.describe()
    for damaged in ("-1", "nan", "soon"):  # a damaged record states no bound
        data = recorder_like_file(tmp_path / f"whole{damaged}.mcap", flush_interval=damaged, seconds=0.5)
        killed.write_bytes(killed_after_chunk(data, 0))
        assert read_controller_state(killed).origin.unclosed_files[killed].flush_interval_s is None


def test_a_bag_of_our_bag_writer_copied_before_close_states_its_flush_interval(tmp_path):
    """What a SIGKILL leaves of the recorder's bag: the file as BagWriter has written it so far."""
    from rbf_controller.bags.writer import BagWriter

    now = [0.0]  # [s] the writer's steady clock, driven here
    rows = state_bags.as_rows([state_bags.smooth_trial(1.0)])
    dims = state_bags.state_dims(("shoulder_joint",), state_bags.FIELDS)
    writer = BagWriter(tmp_path / "recording", compression="zstd", flush_interval=0.25, clock=lambda: now[0])
    channel = writer.add_topic(STATE_TOPIC, state_bags.STATE_TYPE, "")
    for row in rows:
        now[0] = row[0, 0]
        log_time = int(round(row[0, 0] * 1e9))
        writer.write(channel, state_bags.encode_float64_multiarray(dims, 0, row.ravel().tolist()), log_time, log_time)
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(next((tmp_path / "recording").glob("*.mcap")).read_bytes())
    writer.close()
    series = read_controller_state(killed)
    unclosed = series.origin.unclosed_files[killed]
    assert unclosed.flush_interval_s == 0.25 and 0 < len(series) < rows.shape[0]
    assert rows[-1, 0, 0] - series.stamp[-1] <= 0.25 + 0.002  # what was lost: under a flush interval
    assert "at most 0.25 s of messages before the end may be lost" in unclosed.describe()


def test_the_loss_bound_record_name_is_the_writers():
    from rbf_controller.bags import writer as bag_writer

    assert getattr(bag_writer, "LOSS_BOUND_METADATA", LOSS_BOUND_METADATA) == LOSS_BOUND_METADATA


def test_a_closed_bag_reports_no_loss(seeds, tmp_path):
    path = tmp_path / "whole.mcap"
    path.write_bytes(seeds["state_zstd"][0])
    series = read_controller_state(path)
    assert series.origin.unclosed_files == {} and series.origin.truncated_files == () and series.origin.lost_bytes == {}


def main() -> None:
    parser = argparse.ArgumentParser(description="a fuzz campaign over the bag reader; prints a JSON report")
    parser.add_argument("--cases", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as workdir:
        print(json.dumps(campaign(args.cases, args.seed, Path(workdir))))


if __name__ == "__main__":
    main()
