"""Benchmark: how long a full garbage collection takes in a built node, before and after gc.freeze.

    .venv/bin/python benchmarks/gc_pause.py            # the plant and the controller
    .venv/bin/python benchmarks/gc_pause.py --node plant --repeats 50

Builds the node in this process (rclpy, numpy and the node's own objects: what a node process
holds once started), then times gc.collect() `--repeats` times as Python's default collector
would walk the heap, and again after gc.freeze(), which is what ros.runner.collect_for_hot_loop
does for the hot-loop nodes. Prints the tracked objects and the median and max pause [ms]; a
pause longer than the 2 ms control period is a missed slot. It asserts nothing.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time


def pauses_ms(repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        gc.collect()
        times.append((time.perf_counter() - started) * 1e3)
    return times


def measure(node_name: str, repeats: int) -> None:
    import rclpy

    if node_name == "plant":
        from sim_plant.plant_node import PlantNode as NodeType
    else:
        from rbf_controller.nodes.controller import ControllerNode as NodeType
    rclpy.init(args=["gc_pause", "--ros-args", "--log-level", "warn"])
    node = NodeType()
    gc.collect()
    tracked = len(gc.get_objects())
    before = pauses_ms(repeats)
    gc.freeze()
    after = pauses_ms(repeats)
    gc.unfreeze()
    print(f"{node_name}: {tracked} tracked objects; full collection median {statistics.median(before):.2f} ms, "
          f"max {max(before):.2f} ms; after gc.freeze median {statistics.median(after):.3f} ms, "
          f"max {max(after):.3f} ms")
    node.destroy_node()
    rclpy.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--node", choices=("plant", "controller", "both"), default="both")
    parser.add_argument("--repeats", type=int, default=20)
    options = parser.parse_args()
    for name in ("plant", "controller") if options.node == "both" else (options.node,):
        measure(name, options.repeats)


if __name__ == "__main__":
    main()
