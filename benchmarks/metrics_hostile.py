"""Benchmark: `metrics` on hostile and damaged bags — time and peak memory of each refusal.

    .venv/bin/python benchmarks/metrics_hostile.py                 # every case, 10,000 fuzz cases
    .venv/bin/python benchmarks/metrics_hostile.py --fuzz-cases 1000 --cli-cases 50

Prints, asserting nothing:
- for each hostile case (a FIFO, a device, a socket, 1 GiB and sparse 10 GiB zero files, a 2 GB
  chunk declared in a 65 KB file, a zip-bomb chunk, floods of unknown or index records, YAML
  billion laughs, non-UTF-8 and mistyped metadata.yaml, a killed recorder's bag, ...): the exit
  status, the wall time and the peak resident memory (ru_maxrss) of the `metrics` process, and
  its one line on stderr;
- a fuzz campaign (test/test_bag_fuzz.py's seeded mutations of real bags and metadata.yaml, in
  one child process under RLIMIT_AS): cases, outcomes, failures (anything but a read or a
  one-line BagError), the slowest case and the child's peak memory;
- `metrics` itself on a sample of mutated bags: exit statuses, worst time and memory.

The 1 GiB and 10 GiB files need about 1 GiB of real disk (the 10 GiB ones are sparse).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "test"))

import test_bag_fuzz as fuzz  # noqa: E402

METRICS_EXECUTABLE = Path(sys.executable).parent / "metrics"
MAGIC = fuzz.MAGIC
HEAD = fuzz.HEAD
GiB = 2**30


# Runs one command and prints its exit status, wall time [s] and ru_maxrss [KiB]. A child's
# ru_maxrss starts from its parent's resident size at fork (Linux keeps the high-water mark of the
# copied address space across exec), so the command is started from this small interpreter, not
# from the benchmark with its seeds and numpy: the floor it adds is about 10 MiB.
_LAUNCHER = """
import os, subprocess, sys, time
started = time.perf_counter()
process = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=open("stderr.txt", "w"))
_, status, usage = os.wait4(process.pid, 0)
print(os.waitstatus_to_exitcode(status), time.perf_counter() - started, usage.ru_maxrss)
"""


def run_metrics(arguments: list[str], cwd: Path, timeout: float = 300) -> tuple[int, float, float, str]:
    """(exit status, wall time [s], peak resident memory [MiB], stderr) of one `metrics` run."""
    # (--force: each case writes its tables over the last one's)
    result = subprocess.run([sys.executable, "-c", _LAUNCHER, str(METRICS_EXECUTABLE), *arguments,
                             "--out", str(cwd / "out"), "--force"], cwd=cwd, capture_output=True, text=True,
                            timeout=timeout, check=True)
    code, wall, maxrss_kib = result.stdout.split()
    return int(code), float(wall), int(maxrss_kib) / 1024, (cwd / "stderr.txt").read_text()


def _bag_with_metadata(where: Path, name: str, mcap: bytes, metadata: bytes | None) -> Path:
    bag = where / name
    bag.mkdir()
    (bag / f"{name}_0.mcap").write_bytes(mcap)
    if metadata is not None:
        (bag / "metadata.yaml").write_bytes(metadata)
    return bag


def _zeros(path: Path, size: int, *, sparse: bool, prefix: bytes = b"") -> Path:
    with open(path, "wb") as stream:
        stream.write(prefix)
        if sparse:
            stream.truncate(size)
        else:
            block = bytes(2**24)
            for _ in range((size - len(prefix)) // len(block)):
                stream.write(block)
    return path


def hostile_cases(where: Path, seeds: dict) -> dict[str, list[str]]:
    """{case name: the `metrics` arguments}; the files are made under `where`."""
    import zstandard

    state = seeds["state_zstd"][0]
    cases: dict[str, list[str]] = {}
    os.mkfifo(where / "fifo.mcap")
    cases["FIFO as the bag"] = [str(where / "fifo.mcap")]
    cases["/dev/zero as the bag"] = ["/dev/zero"]
    (where / "zero_link.mcap").symlink_to("/dev/zero")
    cases["symlink to /dev/zero named .mcap"] = [str(where / "zero_link.mcap")]
    (where / "loop.mcap").symlink_to(where / "loop.mcap")
    cases["symlink loop"] = [str(where / "loop.mcap")]
    cases["directory as metadata.yaml"] = [str(_bag_with_metadata(where, "metadata_dir", state, None))]
    (where / "metadata_dir" / "metadata.yaml").mkdir()
    listening = socket.socket(socket.AF_UNIX)
    listening.bind(str(where / "socket.mcap"))
    cases["socket as the bag"] = [str(where / "socket.mcap")]

    cases["1 GiB of zeros (.mcap)"] = [str(_zeros(where / "zeros_1g.mcap", GiB, sparse=False))]
    cases["MCAP magic + 1 GiB of zeros"] = [str(_zeros(where / "magic_zeros_1g.mcap", GiB, sparse=False,
                                                       prefix=MAGIC))]
    cases["sparse 10 GiB zero file"] = [str(_zeros(where / "sparse_10g.mcap", 10 * GiB, sparse=True))]
    cases["MCAP magic + sparse 10 GiB of zeros"] = [str(_zeros(where / "magic_sparse_10g.mcap", 10 * GiB,
                                                               sparse=True, prefix=MAGIC))]
    bag = _bag_with_metadata(where, "metadata_sparse", state, None)
    _zeros(bag / "metadata.yaml", 10 * GiB, sparse=True)
    cases["sparse 10 GiB metadata.yaml"] = [str(bag)]

    chunk = fuzz.first_chunk(state)
    declared = bytearray(state)
    struct.pack_into("<Q", declared, chunk + 9 + 16, 2 * 10**9)
    (where / "chunk_2gb.mcap").write_bytes(declared)
    cases[f"chunk declaring 2 GB uncompressed in a {len(state) // 1000} KB file"] = [str(where / "chunk_2gb.mcap")]
    length = bytearray(state)
    struct.pack_into("<Q", length, chunk + 1, 2**64 - 1)
    (where / "record_2e64.mcap").write_bytes(length)
    cases["record length 2^64-1"] = [str(where / "record_2e64.mcap")]
    unclosed = bytes(length[: chunk + 1]) + struct.pack("<Q", 2 * 10**9) + bytes(length[chunk + 9:])
    unclosed = unclosed[: len(unclosed) - 200]  # no footer: a file not closed, its record runs past the end
    (where / "record_2gb_unclosed.mcap").write_bytes(unclosed)
    cases["record length 2 GB in a file not closed"] = [str(where / "record_2gb_unclosed.mcap")]

    for name, size in (("zip bomb chunk: 1 GiB of zero records (at the cap)", GiB),
                       ("zip bomb chunk: 256 MiB of zero records", 2**28)):
        records = zstandard.ZstdCompressor(level=19).compress(bytes(size))
        body = struct.pack("<QQQI", 0, 0, size, 0) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(records))
        path = where / f"bomb_{size}.mcap"
        path.write_bytes(MAGIC + HEAD.pack(0x01, 8) + bytes(8) + HEAD.pack(0x06, len(body) + len(records))
                         + body + records)
        cases[name + f" in {path.stat().st_size // 1000} KB"] = [str(path)]
    flood = MAGIC + HEAD.pack(0x01, 8) + bytes(8) + HEAD.pack(0x7F, 0) * 10**6
    (where / "unknown_flood.mcap").write_bytes(flood)
    cases["10^6 unknown-opcode records"] = [str(where / "unknown_flood.mcap")]
    index_flood = MAGIC + HEAD.pack(0x01, 8) + bytes(8) + (HEAD.pack(0x07, 6) + bytes(6)) * 10**6
    (where / "index_flood.mcap").write_bytes(index_flood)
    cases["10^6 message-index records, no chunk"] = [str(where / "index_flood.mcap")]

    laughs = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    laughs += [f"{chr(98 + k)}: &{chr(98 + k)} [" + ", ".join([f"*{chr(97 + k)}"] * 9) + "]" for k in range(8)]
    metadata = {
        "YAML billion laughs metadata.yaml": "\n".join(laughs) + "\nrosbag2_bagfile_information:\n  compression_format: *i\n",
        "metadata.yaml not UTF-8": b"rosbag2_bagfile_information:\n  version: \xff\xfe\n",
        "metadata.yaml relative_file_paths: 5": "rosbag2_bagfile_information:\n  relative_file_paths: 5\n",
        "metadata.yaml storage_identifier a list": "rosbag2_bagfile_information:\n  storage_identifier: [mcap]\n",
        "metadata.yaml YAML syntax error": "rosbag2_bagfile_information:\n  version: [1, 2\n  other: {\n",
        "metadata.yaml nested 100,000 deep": "a: " + "[" * 100_000 + "]" * 100_000,
        "metadata.yaml a 10^5-digit integer": "rosbag2_bagfile_information: {version: 1" + "9" * 100_000 + "}",
        "metadata.yaml 3.9 MiB of file names": "rosbag2_bagfile_information:\n  relative_file_paths:\n"
                                               + "  - missing.mcap\n" * 240_000,
        "metadata.yaml lists /dev/zero": "rosbag2_bagfile_information:\n  relative_file_paths: [/dev/zero]\n",
    }
    for k, (name, text) in enumerate(metadata.items()):
        raw = text.encode() if isinstance(text, str) else text
        cases[name] = [str(_bag_with_metadata(where, f"metadata_{k}", state, raw))]
    bag = _bag_with_metadata(where, "metadata_zeros_1g", state, None)
    _zeros(bag / "metadata.yaml", GiB, sparse=False)
    cases["1 GiB of zeros as metadata.yaml"] = [str(bag)]

    whole = fuzz.recorder_like_file(where / "recorder_whole.mcap", flush_interval="1.0", seconds=4.0)
    (where / "recorder_killed.mcap").write_bytes(fuzz.killed_after_chunk(whole, 5))
    cases["killed recorder's bag (reads, with the loss bound)"] = [str(where / "recorder_killed.mcap")]
    (where / "cut_mid_chunk.mcap").write_bytes(whole[: len(whole) * 2 // 3])
    cases["bag cut inside a chunk (reads)"] = [str(where / "cut_mid_chunk.mcap")]
    cases["valid bag (reads)"] = [str(where / "recorder_whole.mcap")]
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fuzz-cases", type=int, default=10_000, help="fuzz campaign cases (default 10,000)")
    parser.add_argument("--cli-cases", type=int, default=200, help="mutated bags given to `metrics` (default 200)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        where = Path(scratch)
        seeds = fuzz.make_seeds(where / "seeds")
        cases = hostile_cases(where, seeds)
        print(f"{'case':<62} {'exit':>4} {'time [s]':>9} {'peak [MiB]':>10}  stderr")
        worst_time, worst_memory = (0.0, ""), (0.0, "")
        for name, arguments in cases.items():
            code, wall, memory, stderr = run_metrics(arguments, where)
            lines = [line for line in stderr.splitlines() if not line.startswith("wrote ")]
            shown = lines[0] if lines else ""
            print(f"{name:<62} {code:>4} {wall:>9.3f} {memory:>10.0f}  {shown[:160]}"
                  + (f" (+{len(lines) - 1} lines)" if len(lines) > 1 else ""))
            worst_time = max(worst_time, (wall, name))
            worst_memory = max(worst_memory, (memory, name))
        print(f"worst time: {worst_time[0]:.3f} s ({worst_time[1]}); worst peak memory: {worst_memory[0]:.0f} MiB "
              f"({worst_memory[1]})")

        started = time.perf_counter()
        report = fuzz.run_campaign_in_child(args.fuzz_cases, args.seed, timeout=3600)
        totals = Counter()
        for counts in report["outcomes"].values():
            totals.update(counts)
        print(f"\nfuzz campaign: {report['cases']} cases in {time.perf_counter() - started:.1f} s, "
              f"{len(report['failures'])} failures; outcomes: "
              + ", ".join(f"{outcome} {count}" for outcome, count in totals.most_common()))
        for label, counts in report["outcomes"].items():
            print(f"  {label:<28} " + ", ".join(f"{outcome} {count}" for outcome, count in sorted(counts.items())))
        for failure in report["failures"][:20]:
            print(f"  FAILURE {failure}")
        print(f"  slowest case {report['slowest'][0] * 1000:.1f} ms ({report['slowest'][1]}); "
              f"peak memory of the campaign's process {report['peak_rss_mib']:.0f} MiB")

        rng = random.Random(args.seed)
        seed_bytes = [data for data, _ in seeds.values()]
        names = sorted(name for name, (_, reading) in seeds.items() if reading == "state")
        codes, cli_time, cli_memory, bad = Counter(), (0.0, ""), (0.0, ""), []
        for index in range(args.cli_cases):
            name = names[index % len(names)]
            mutation = rng.choice(sorted(fuzz.MUTATIONS))
            path = where / "cli_case.mcap"
            path.write_bytes(fuzz.mutate(mutation, seeds[name][0], seed_bytes, rng))
            code, wall, memory, stderr = run_metrics([str(path)], where)
            codes[code] += 1
            errors = [line for line in stderr.splitlines() if not line.startswith(("wrote ", "metrics: warning:"))]
            if "Traceback" in stderr or (code != 0 and len(errors) != 1) or code not in (0, 2, 3):
                bad.append(f"{mutation} of {name}: exit {code}: {stderr[-300:]!r}")
            cli_time = max(cli_time, (wall, f"{mutation} of {name}"))
            cli_memory = max(cli_memory, (memory, f"{mutation} of {name}"))
        print(f"\nmetrics on {args.cli_cases} mutated bags: exit statuses "
              + ", ".join(f"{code}: {count}" for code, count in sorted(codes.items()))
              + f"; {len(bad)} not one line or a traceback; worst {cli_time[0]:.3f} s ({cli_time[1]}), "
              f"{cli_memory[0]:.0f} MiB ({cli_memory[1]})")
        for line in bad[:10]:
            print(f"  BAD {line}")


if __name__ == "__main__":
    main()
