"""Benchmark: `metrics` on the 12 bags of a study, and on a one-hour bag.

    .venv/bin/python benchmarks/metrics_bags.py                          # synthetic study-sized bags
    .venv/bin/python benchmarks/metrics_bags.py --bags results/nodes/bags # the bags `experiment` wrote
    .venv/bin/python benchmarks/metrics_bags.py --against HEAD~3          # reading speed: now vs a commit
    .venv/bin/python benchmarks/metrics_bags.py --libraries               # and the mcap library's readers

Prints, asserting nothing:
- decoding speed of the bag reader (controller_state messages/s, in this process); with
  --against REV also that of the bag reader as it was at git revision REV, on the same bags,
  the two read in turn (best of --repeat rounds each, so that other load hits both alike), and
  the ratio; with --libraries also the mcap library's reader (messages only) and mcap_ros2's
  decoder on the same bags, the reason the reader walks the records by hand;
- wall time of the `metrics` command on the 12 bags, tables only and with the report (figures
  included); target: under 10 s;
- reading speed of the bag reader on a one-hour bag (1.8 million controller_state messages), in
  MiB/s of file and messages/s, and the peak resident memory of `metrics` on it; target: under 1 GiB.

Synthetic bags are written with the package's BagWriter, as the recorder writes them: one
serialised Float64MultiArray is used as a template and only its 12 doubles change per message.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rbf_controller.bags.reader import read_controller_state  # noqa: E402
from rbf_controller.bags.writer import BagWriter  # noqa: E402
from rbf_controller.core.state_layout import STATE_FIELDS  # noqa: E402
from rbf_controller.study.closed_loop import simulate  # noqa: E402
from rbf_controller.study.config import StudyConfig  # noqa: E402

STATE_TYPE = "std_msgs/msg/Float64MultiArray"
QOS = "- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: volatile\n"


def state_template() -> bytes:
    """CDR of a controller_state message (one joint) up to its data: the 12 doubles are appended."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    message = Float64MultiArray()
    message.layout.dim = [MultiArrayDimension(label="shoulder_joint", size=1, stride=len(STATE_FIELDS)),
                          MultiArrayDimension(label=",".join(STATE_FIELDS), size=len(STATE_FIELDS),
                                              stride=len(STATE_FIELDS))]
    message.data = [0.0] * len(STATE_FIELDS)
    return bytes(serialize_message(message))[: -8 * len(STATE_FIELDS)]


def write_state_bag(folder: Path, rows: np.ndarray, repeat: int = 1) -> int:
    """A bag of `rows` (N, 12) controller_state messages, repeated `repeat` times; returns the count."""
    prefix = state_template()
    stamps = rows[:, 0].copy()
    duration = stamps[-1] - stamps[0] + (stamps[1] - stamps[0])
    with BagWriter(folder, compression="zstd") as bag:
        channel = bag.add_topic("/controller_state", STATE_TYPE, QOS)
        count = 0
        for block in range(repeat):
            shifted = rows.copy()
            shifted[:, 0] = stamps + block * duration
            payloads = [prefix + row.tobytes() for row in shifted]
            for stamp, payload in zip(shifted[:, 0], payloads):
                time_ns = int(round(stamp * 1e9))
                bag.write(channel, payload, time_ns, time_ns)
                count += 1
    return count


def synthetic_bags(out: Path) -> list[Path]:
    """The 12 trials of the study, simulated offline and written as recorder-like bags."""
    study = StudyConfig.from_file(REPO / "config" / "study.yaml")
    trials = study.trials()
    bags = []
    for trial, record in zip(trials, simulate(trials, study.plant, study.samples)):
        rows = np.column_stack([record.time, record.reference, np.zeros_like(record.time), record.position,
                                record.velocity, record.error, np.zeros_like(record.time), record.combined_error,
                                record.disturbance_estimate, record.weight_norm, record.torque, record.pwm])
        write_state_bag(out / trial.name, rows)
        bags.append(out / trial.name)
    return bags


# Times one pass of a revision's read_controller_state over the bags, in a fresh process that
# imports that revision's package (the reader was rbf_controller/bag_reader.py before the
# bags/ subpackage). Prints the seconds and the messages read.
_READ_ONCE = """
import sys, time
sys.path.insert(0, sys.argv[1])
try:
    from rbf_controller.bags.reader import read_controller_state
except ImportError:
    from rbf_controller.bag_reader import read_controller_state
bags = sys.argv[2:]
started = time.perf_counter()
count = sum(len(read_controller_state(bag, fields=("stamp", "reference", "position", "pwm"))) for bag in bags)
print(time.perf_counter() - started, count)
"""


def package_at_revision(revision: str, into: Path) -> Path:
    """The rbf_controller package as it was at git `revision`, extracted under `into`."""
    archive = subprocess.run(["git", "archive", revision, "rbf_controller"], cwd=REPO, check=True,
                             capture_output=True).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def compare_readers(bags: list[Path], revision: str, repeat: int, scratch: Path) -> None:
    """Print the reading speed of today's reader and of the one at `revision`, and their ratio.

    Each round reads the bags once with each, in turn, each in its own process (so that other
    load hits both alike and neither warms the other's caches); the best round counts.
    """
    roots = {"now": REPO, revision: package_at_revision(revision, scratch / "before")}
    best = {name: math.inf for name in roots}
    count = 0
    for _ in range(repeat):
        for name, root in roots.items():
            result = subprocess.run([sys.executable, "-c", _READ_ONCE, str(root), *map(str, bags)], check=True,
                                    capture_output=True, text=True)
            seconds, count = result.stdout.split()
            best[name] = min(best[name], float(seconds))
    count = int(count)
    print(f"reading speed, best of {repeat}: now {count / best['now']:,.0f} msg/s, at {revision} "
          f"{count / best[revision]:,.0f} msg/s: now/before = {best[revision] / best['now']:.3f}")


def library_speeds(bags: list[Path], repeat: int) -> None:
    """Print the controller_state messages/s of the mcap library's reader, without and with
    mcap_ros2's decoder, and of the bag reader, on the same bags (best of `repeat`, CPU time)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    def mcap_messages(decoded: bool) -> int:
        count = 0
        for bag in bags:
            for file in sorted(bag.glob("*.mcap")):
                with open(file, "rb") as stream:
                    if decoded:
                        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
                        messages = reader.iter_decoded_messages(topics=["/controller_state"], log_time_order=False)
                    else:
                        messages = make_reader(stream).iter_messages(topics=["/controller_state"],
                                                                     log_time_order=False)
                    count += sum(1 for _ in messages)
        return count

    readers = {
        "bag reader (4 fields)": lambda: sum(len(read_controller_state(bag, fields=("stamp", "reference", "position",
                                                                                   "pwm"))) for bag in bags),
        "mcap iter_messages (records only)": lambda: mcap_messages(False),
        "mcap + mcap_ros2 decoder": lambda: mcap_messages(True),
    }
    for name, read in readers.items():
        best = math.inf
        for _ in range(repeat):
            started = time.process_time()
            count = read()
            best = min(best, time.process_time() - started)
        print(f"  {name}: {count / best:,.0f} msg/s")


def timed_metrics(arguments: list[str]) -> tuple[float, float]:
    """(wall time [s], peak resident memory [MiB]) of the metrics command in a fresh process."""
    code = ("import resource, sys\nfrom rbf_controller.scoring.metrics_cli import main\n"
            f"code = main({arguments!r})\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\nsys.exit(code)\n")
    started = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                            env=os.environ.copy())
    wall = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"metrics failed: {result.stderr}")
    return wall, int(result.stderr.strip().splitlines()[-1]) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bags", type=Path, help="folder of study bags (default: write synthetic ones)")
    parser.add_argument("--hours", type=float, default=1.0, help="length of the long bag [h] (default 1)")
    parser.add_argument("--against", metavar="REV", help="also time the bag reader of git revision REV")
    parser.add_argument("--libraries", action="store_true", help="also time the mcap library's readers")
    parser.add_argument("--repeat", type=int, default=5,
                        help="rounds of the --against and --libraries comparisons (default 5)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        if args.bags:
            bags = sorted(p for p in args.bags.iterdir() if p.is_dir())
        else:
            started = time.perf_counter()
            bags = synthetic_bags(scratch / "bags")
            print(f"wrote 12 synthetic study bags in {time.perf_counter() - started:.1f} s")

        started = time.perf_counter()
        count = sum(len(read_controller_state(bag, fields=("stamp", "reference", "position", "pwm"))) for bag in bags)
        seconds = time.perf_counter() - started
        print(f"bag reader: {count:,} controller_state messages in {seconds:.2f} s = {count / seconds:,.0f} msg/s "
              "(4 fields kept)")
        if args.libraries:
            print(f"reading speed, best of {args.repeat}, CPU time:")
            library_speeds(bags, args.repeat)
        if args.against:
            compare_readers(bags, args.against, args.repeat, scratch)

        tables, _ = timed_metrics([str(b) for b in bags] + ["--out", str(scratch / "tables")])
        report, memory = timed_metrics([str(b) for b in bags] + ["--out", str(scratch / "tables"), "--force",
                                                                 "--report", str(scratch / "report")])
        print(f"metrics on the {len(bags)} bags, tables only: {tables:.2f} s; with the report and figures: "
              f"{report:.2f} s (target < 10 s); peak memory {memory:.0f} MiB")

        one_trial = read_controller_state(bags[0])
        rows = np.column_stack([one_trial[name] for name in STATE_FIELDS])
        repeat = max(1, int(round(args.hours * 3600 / (len(rows) * 0.002))))
        started = time.perf_counter()
        long_bag = scratch / "one_hour"
        messages = write_state_bag(long_bag, rows, repeat)
        size = sum(f.stat().st_size for f in long_bag.glob("*.mcap"))
        print(f"long bag: {messages:,} messages ({messages * 0.002 / 3600:.2f} h at 500 Hz, "
              f"{size / 2**20:.0f} MiB) written in {time.perf_counter() - started:.1f} s")
        best = math.inf
        for _ in range(args.repeat):
            started = time.perf_counter()
            read_controller_state(long_bag, fields=("stamp", "reference", "position", "pwm"))
            best = min(best, time.perf_counter() - started)
        print(f"bag reader on the long bag, best of {args.repeat}: {best:.2f} s = {size / 2**20 / best:.0f} MiB/s of "
              f"file, {messages / best:,.0f} msg/s (every chunk decompressed and its CRC checked)")
        wall, memory = timed_metrics([str(long_bag), "--out", str(scratch / "long")])
        print(f"metrics on the long bag: {wall:.1f} s, {messages / wall:,.0f} msg/s, "
              f"peak resident memory {memory:.0f} MiB (target < 1024 MiB)")


if __name__ == "__main__":
    main()
