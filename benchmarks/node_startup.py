"""How long each node takes to start: from exec to its "ready" log line, median of N runs.

    .venv/bin/python benchmarks/node_startup.py [--runs 5] [--nodes controller,plant,reference,recorder]

Each node is started alone (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, the ROS_DOMAIN_ID of the
environment, 0 if unset) and timed from the fork to the line it logs once it is built: the
controller's "controlling ...", the plant's "simulating ...", the reference's "published a ..."
(it publishes its latched trajectory in its constructor, so this is also its first message), the
recorder's "recording ...". Then it is stopped with SIGINT. Also prints the total of
`python -X importtime -c "import rbf_controller.nodes.controller"` (the imports alone).

Timing only: run it on an otherwise quiet machine to compare two versions of the code (e.g.
with PYTHONPATH pointing at another checkout's source tree).
"""

from __future__ import annotations

import argparse
import os
import re
import selectors
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
READY = {
    "controller": ([], "controlling "),
    "plant": ([], "simulating "),
    "reference": ([], "published a "),
    "recorder": (["-p", "topics:=[joint_states]"], "recording "),
}
TIMEOUT = 60.0  # [s] a node that is not ready by then is reported as failed


def time_to_ready(node: str, env: dict, workdir: Path) -> float:
    """[s] from starting `node` to its ready line (see the module docstring)."""
    extra, marker = READY[node]
    args = [str(BIN / node), "--ros-args", *extra]
    if node == "recorder":
        args += ["-p", f"output:={workdir / f'bag_{time.monotonic_ns()}'}"]
    started = time.perf_counter()
    process = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    output = b""
    try:
        while time.perf_counter() - started < TIMEOUT:
            if not selector.select(timeout=0.5):
                if process.poll() is not None:
                    break
                continue
            chunk = os.read(process.stdout.fileno(), 65536)
            if not chunk:
                break
            output += chunk
            if marker.encode() in output:
                return time.perf_counter() - started
        raise RuntimeError(f"{node} not ready within {TIMEOUT:g} s:\n{output.decode(errors='replace')}")
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()


def import_times_us(module: str, env: dict) -> tuple[int, int]:
    """(the total import time of a `python -c "import <module>"` process, the cumulative time of
    `module` itself) [µs], from -X importtime (the total: the sum of the top-level entries)."""
    result = subprocess.run([sys.executable, "-X", "importtime", "-c", f"import {module}"], env=env,
                            capture_output=True, text=True, check=True)
    total = own = 0
    for line in result.stderr.splitlines():
        match = re.match(r"import time:\s+\d+ \|\s+(\d+) \| (\s*)(\S+)", line)
        if match and not match.group(2):  # no indent: a top-level import
            total += int(match.group(1))
            if match.group(3) == module:
                own = int(match.group(1))
    return total, own


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--nodes", default="controller,plant,reference,recorder")
    args = parser.parse_args(argv)
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    with tempfile.TemporaryDirectory(prefix="node_startup_") as workdir:
        for node in args.nodes.split(","):
            times = [time_to_ready(node, env, Path(workdir)) for _ in range(args.runs)]
            print(f"{node:10s} ready after {statistics.median(times) * 1e3:7.0f} ms (median of {args.runs}; "
                  f"{', '.join(f'{t * 1e3:.0f}' for t in times)})", flush=True)
    module = "rbf_controller.nodes.controller"
    totals, owns = zip(*(import_times_us(module, env) for _ in range(args.runs)))
    print(f"python -X importtime -c 'import {module}': total {statistics.median(totals) / 1e3:.0f} ms, "
          f"{module} {statistics.median(owns) / 1e3:.0f} ms (medians of {args.runs}; totals "
          f"{', '.join(f'{t / 1e3:.0f}' for t in totals)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
