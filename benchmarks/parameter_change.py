"""Benchmark: what a run-time parameter change costs the controller, and on which side of a step.

    ROS_DOMAIN_ID=<yours> ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
        .venv/bin/python benchmarks/parameter_change.py                  # the arm (config/qarm4.yaml)
    .venv/bin/python benchmarks/parameter_change.py --params-file config/controller.yaml --repeats 50

Builds the controller node in this process (in the shell's ROS domain; it exchanges no message)
and changes `eta` `--repeats` times, timing the two halves separately: the on-set callback
(rclpy's set_parameters: validation of the whole config, then `_prepare_config` building its
core; served by the executor between steps) and `ControlLoop.apply_config` (what the next step
does with it: swap the core, carry the weights, one log line). Prints median and max [ms] of each, and
the first call's. On the arm the validation had rebuilt the Pinocchio model of the URDF
(1.0 of its 1.4 ms) and the step had built the core again (1.8 ms, inside the step): a step
now only swaps. It asserts nothing.
"""

from __future__ import annotations

import argparse
import statistics
import time


def milliseconds(times: list[float]) -> str:
    return f"median {statistics.median(times) * 1e3:.2f} ms, max {max(times) * 1e3:.2f} ms, first {times[0] * 1e3:.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params-file", default="config/qarm4.yaml")
    parser.add_argument("--repeats", type=int, default=20)
    options = parser.parse_args()

    import rclpy
    from rclpy.parameter import Parameter

    rclpy.init(args=["parameter_change", "--ros-args", "--log-level", "warn", "--params-file", options.params_file])
    from rbf_controller.nodes.controller import ControllerNode

    node = ControllerNode()
    base = list(node.config.eta)
    on_set, step = [], []
    for i in range(options.repeats):
        started = time.perf_counter()
        (result,) = node.set_parameters([Parameter("eta", value=[value + 1.0 + i for value in base])])
        on_set.append(time.perf_counter() - started)
        assert result.successful, result.reason
        started = time.perf_counter()
        node.loop.apply_config(node.parameters.config)
        step.append(time.perf_counter() - started)
    print(f"{options.params_file} (model {node.config.model}, {node.config.n_joints} joint(s)), {options.repeats} "
          f"changes of eta:\n  on-set callback (validate, build the core): {milliseconds(on_set)}\n"
          f"  applied at the step (swap):                {milliseconds(step)}")
    node.loop.close()
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
