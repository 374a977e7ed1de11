"""Benchmark: what a run-time parameter change costs the controller, and on which side of a step.

    .venv/bin/python benchmarks/parameter_change.py --part callback   # no ROS traffic
    ROS_DOMAIN_ID=<yours> ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
        .venv/bin/python benchmarks/parameter_change.py --part nodes      # the running arm
    .venv/bin/python benchmarks/parameter_change.py --part nodes --controller-command OTHER/.venv/bin/controller
    .venv/bin/python benchmarks/parameter_change.py --part callback --params-file config/controller.yaml --repeats 50

Two parts (`--part`, default both), both in the shell's ROS domain (ROS_DOMAIN_ID; run the
nodes part where no other DDS traffic shares it, e.g. in a private network namespace). Asserts
nothing.

`callback`: builds the controller node in this process (it exchanges no message) and changes
`eta` `--repeats` times, timing the two halves separately: the on-set callback (rclpy's
set_parameters: validation of the whole config, then `ControlLoop.prepare` building its core with
the running model) and `ControlLoop.apply_config` (what the next step does with it: swap the core, carry
the weights, one log line). Prints median and max [ms] of each, and the first call's.

`nodes`: issue 21's scenario on the running arm. `plant -p model:=qarm4` (the MuJoCo twin, wall
clock, 500 Hz, not lock-step), `controller --params-file config/qarm4.yaml` (Pinocchio on the
URDF) and `reference` (a latched sine of 0.3 rad and 2 s on the four joints) as processes; once
the arm tracks (`--warmup` s), this process makes `--rounds` rounds of seven separate
set_parameters calls in a row (lambda, eta, mu, gamma, s_scale, torque_per_pwm, pwm_limit; each
sent when the previous one was answered; rounds alternate between two valid value sets and
lower pwm_limit a little each time, so every call is a change), `--spacing` s apart. It records
every joint_pwm_cmd, joint_states and controller_state with the publishers' (source)
timestamps, which do not depend on when this process wakes up (benchmarks/realtime.py's
Monitor). Printed: over the quiet second before each round, the gaps between commands and
between steps (controller_state, one per step) and each step's reaction (its controller_state
published less its JointState published); per parameter, over the rounds, within [request
sent, reply + 20 ms]: the longest gap between commands and between steps and the longest
reaction (p50/max over the rounds), the plant's states no step answered, commands of PWM 0; the
reaction of the step that applied each change (the first after its "configuration changed"
line: the step the callback served before it could delay); from the controller's log, state
timeouts ("no joint_states for") and each change's callback ("validated and built in X ms").
The load average is printed: on a shared machine the tail follows it.

Measured here (2 CPUs shared with other workers; 8 rounds, 56 changes per run; "main" is the
controller before issue 21's fix, run alternately with the fixed one, load average 1.5-4.9):

| | before (2 runs) | after (2 runs) |
| --- | --- | --- |
| the parameter callback [ms], median / max | 6.5, 6.2 / 32, 14 | 0.72, 0.74 / 5.3, 4.8 |
| reaction of the step applying a change [ms], p50 / max | 4.0, 3.7 / 14, 13 | 2.7, 2.2 / 8.8, 11 |
| state timeouts in the run (quiet seconds included) | 34, 43 | 14, 16 |
| PWM 0 commands in the run | 57, 51 | 13, 30 |
| longest gap between commands [ms] | 42, 17 | 15, 18 |
| quiet: reaction p50 / p99 [ms] | 1.1 / 9.5, 6.3 | 0.8 / 7.8, 7.0 |

A later run of the fixed controller at load average 3.9-4.8: callback median 1.04 ms (max 4.7),
the applying step's reaction p50 2.7 ms (max 8.4), no state timeout and no PWM 0 in 7,366
commands; the quiet seconds' reaction p50 1.0, p99 4.4, max 9.1 ms.

Before, the callback rebuilt the URDF's Pinocchio model (1.1 ms on an idle CPU, 5-6 ms here
under load) on the thread that steps, at whatever moment the executor's 50 ms housekeeping fell
due, so a JointState arriving meanwhile waited; under load that passed the 10 ms state timeout
(issue 21: "no joint_states for 14.4 ms", then PWM 0). After: a change of gains keeps the
running model (the callback is the validation, 0.3 ms, and the estimator's build, 0.1 ms, plus
rclpy's service and parameter-event work, about 0.8 ms: 1.2-1.6 ms of CPU for the whole
housekeeping call that serves it, measured in the process), and the runner serves housekeeping
right after a step, when the next JointState is 2 ms away. What remains in the tail is the
machine's: the quiet seconds have reactions of 10 ms too (the controller descheduled). The callback part: on-set 0.59 ms median (1.8 ms before, 1.3 of it the model), the
step's swap 0.06 ms.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

ARM_JOINTS = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint"]
# The seven parameters of issue 21's stall, two valid sets each (config/qarm4.yaml's and a
# nearby one); pwm_limit is a lower-only limit, so it is lowered a little in every round.
CHANGES = (
    ("lambda", [30.0, 30.0, 30.0, 100.0], [33.0, 33.0, 33.0, 110.0]),
    ("eta", [10.0, 10.0, 10.0, 100.0], [11.0, 11.0, 11.0, 110.0]),
    ("mu", [100.0, 100.0, 100.0, 1000.0], [110.0, 110.0, 110.0, 1100.0]),
    ("gamma", 1.0, 1.1),
    ("s_scale", 1.0, 1.1),
    ("torque_per_pwm", [10.0, 10.0, 10.0, 5.0], [9.5, 9.5, 9.5, 4.75]),
    ("pwm_limit", None, None),  # lowered a little in every round (LOWER_ONLY)
)
LOWER_ONLY = {"pwm_limit": lambda round_index: 0.99 - 0.01 * round_index}
WINDOW_AFTER_REPLY_NS = 20_000_000  # a change's window: from the request to 20 ms after its reply


def milliseconds(times: list[float]) -> str:
    return f"median {statistics.median(times) * 1e3:.2f} ms, max {max(times) * 1e3:.2f} ms, first {times[0] * 1e3:.2f} ms"


def callback_part(params_file: str, repeats: int) -> None:
    import rclpy
    from rclpy.parameter import Parameter

    rclpy.init(args=["parameter_change", "--ros-args", "--log-level", "warn", "--params-file", params_file])
    from rbf_controller.nodes.controller import ControllerNode

    node = ControllerNode()
    base = list(node.config.eta)
    on_set, step = [], []
    for i in range(repeats):
        started = time.perf_counter()
        (result,) = node.set_parameters([Parameter("eta", value=[value + 1.0 + i for value in base])])
        on_set.append(time.perf_counter() - started)
        assert result.successful, result.reason
        started = time.perf_counter()
        node.loop.apply_config(node.parameters.config)
        step.append(time.perf_counter() - started)
    print(f"{params_file} (model {node.config.model}, {node.config.n_joints} joint(s)), {repeats} "
          f"changes of eta:\n  on-set callback (validate, build the core): {milliseconds(on_set)}\n"
          f"  applied at the step (swap):                {milliseconds(step)}")
    node.loop.close()
    node.destroy_node()
    rclpy.shutdown()


# -- the running arm -----------------------------------------------------------------------------

def all_zero(raw: bytes) -> int:
    """1 if the Float64MultiArray in `raw` (CDR) holds only zeros, else 0."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    data = deserialize_message(raw, Float64MultiArray).data
    return int(len(data) > 0 and not any(data))


class ParameterCaller(threading.Thread):
    """Seven separate set_parameters calls in a row per round, on its own context and thread;
    `calls` is (round, name, sent ns, replied ns (system clock), successful, reason)."""

    def __init__(self, domain: int, rounds: int, spacing: float, start_at: float) -> None:
        super().__init__(daemon=True)
        self.domain, self.rounds, self.spacing, self.start_at = domain, rounds, spacing, start_at
        self.calls: list[tuple] = []
        self.error: str | None = None

    def run(self) -> None:
        import rclpy
        from rcl_interfaces.srv import SetParameters
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter

        context = rclpy.Context()
        rclpy.init(context=context, domain_id=self.domain)
        node = rclpy.create_node("parameter_change_caller", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            client = node.create_client(SetParameters, "/controller/set_parameters")
            if not client.wait_for_service(timeout_sec=30.0):
                self.error = "no /controller/set_parameters service"
                return
            for round_index in range(self.rounds):
                time.sleep(max(0.0, self.start_at + round_index * self.spacing - time.monotonic()))
                for name, *values in CHANGES:
                    value = LOWER_ONLY[name](round_index) if name in LOWER_ONLY else values[(round_index + 1) % 2]
                    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
                    sent = time.time_ns()
                    future = client.call_async(request)
                    executor.spin_until_future_complete(future, timeout_sec=5.0)
                    replied = time.time_ns()
                    result = future.result()
                    ok = result is not None and result.results[0].successful
                    self.calls.append((round_index, name, sent, replied, ok,
                                       "" if result is None else result.results[0].reason))
        finally:
            executor.shutdown()
            node.destroy_node()
            context.try_shutdown()


def gaps_in(times_ns: np.ndarray, start_ns: int, end_ns: int) -> np.ndarray:
    """[ns] the gaps between consecutive `times_ns` (sorted) of the intervals that overlap
    [start_ns, end_ns]."""
    if len(times_ns) < 2:
        return np.zeros(0)
    gaps = np.diff(times_ns)
    overlaps = (times_ns[1:] >= start_ns) & (times_ns[:-1] <= end_ns)
    return gaps[overlaps]


def ms(values_ns) -> str:
    values = np.asarray(values_ns, dtype=float) * 1e-6
    if values.size == 0:
        return "-"
    return f"{np.median(values):.2f}/{values.max():.2f}"


def nodes_part(args) -> None:
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from rbf_controller.study.node_trials import executable, ros_environment, stop
    from realtime import Monitor, first_value_ns, header_stamp_ns

    domain = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    env = ros_environment(domain)
    duration = args.warmup + args.rounds * args.spacing + 10.0
    folder = Path(tempfile.mkdtemp(prefix="parameter_change_"))
    commands = {
        "reference": ["-p", "shape:=sine", "-p", "amplitude:=0.3", "-p", "period:=2.0", "-p", "start_delay:=0.2",
                      "-p", f"joints:=[{','.join(ARM_JOINTS)}]", "-p", f"duration:={duration:g}"],
        "controller": ["--params-file", str(REPO / "config" / "qarm4.yaml"), *args.controller_args],
        "plant": ["-p", "model:=qarm4"],
    }
    capacity = int(duration * 500 * 1.2) + 10_000
    monitor = Monitor(domain, "reliable", {"joint_pwm_cmd": (Float64MultiArray, all_zero),
                                              "joint_states": (JointState, header_stamp_ns),
                                              "controller_state": (Float64MultiArray, first_value_ns)}, capacity)
    processes, logs = {}, {}
    load_before = os.getloadavg()
    try:
        for name, arguments in commands.items():
            logs[name] = folder / f"{name}.log"
            with open(logs[name], "w") as log:
                program = args.controller_command if name == "controller" and args.controller_command \
                    else [executable(name)]
                processes[name] = subprocess.Popen([*program, "--ros-args", *arguments], stdout=log,
                                                   stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic_ns() + int(60e9)
        monitor.spin_until(deadline, lambda: monitor.count["joint_pwm_cmd"] > 0)
        if monitor.count["joint_pwm_cmd"] == 0:
            raise SystemExit(f"no command within 60 s; logs in {folder}")
        caller = ParameterCaller(domain, args.rounds, args.spacing, time.monotonic() + args.warmup)
        caller.start()
        end = time.monotonic_ns() + int((args.warmup + args.rounds * args.spacing + 0.5) * 1e9)
        monitor.spin_until(end, lambda: not caller.is_alive())
        monitor.spin_until(time.monotonic_ns() + int(0.5e9))
        caller.join(timeout=10.0)
    finally:
        for name in ("controller", "plant", "reference"):  # the controller first: no state timeout at the end
            if name in processes:
                stop(processes[name])
        monitor.close()
    load_after = os.getloadavg()
    if caller.error:
        raise SystemExit(caller.error)

    def source(name: str) -> np.ndarray:
        rows = monitor.data[name][:monitor.count[name]]
        return rows[np.argsort(rows[:, 1])]

    command_rows, state_rows, step_rows = source("joint_pwm_cmd"), source("joint_states"), source("controller_state")
    command_ns, step_ns, plant_ns = command_rows[:, 1], step_rows[:, 1], state_rows[:, 1]
    # The JointState stamps a step answered (controller_state's stamp is a float64 of seconds,
    # exact to ≈ 0.2 µs): compared at 10 µs, far below the 2 ms between states.
    answered = set((step_rows[:, 4] // 10_000).tolist())

    # Each step's reaction: controller_state published (one per step, right after its command)
    # minus its JointState published, both by the publishers' clocks (this machine's).
    published_at = dict(zip((state_rows[:, 4] // 10_000).tolist(), plant_ns.tolist()))
    step_of = np.array([published_at.get(stamp, -1) for stamp in (step_rows[:, 4] // 10_000).tolist()])
    known = step_of >= 0
    reaction_ns, reaction_at = step_ns[known] - step_of[known], step_of[known]

    log = logs["controller"].read_text()
    timeouts = re.findall(r"no joint_states for ([0-9.]+) ms", log)
    applied = len(re.findall(r"configuration changed", log))
    built = [float(v) for v in re.findall(r"validated and built in ([0-9.]+) ms", log)]
    refused = [c for c in caller.calls if not c[4]]
    # The step that applied each change (it logs "configuration changed" before its command):
    # its reaction is what the change's callback, served before it, cost it.
    applied_at = [int(sec) * 1_000_000_000 + int(nsec) for sec, nsec in
                  re.findall(r"\[(\d+)\.(\d+)\] \[controller\]: configuration changed", log)]
    applying = [np.searchsorted(step_ns, t) for t in applied_at]
    applying_reaction = [step_ns[i] - published_at.get(int(step_rows[i, 4] // 10_000), step_ns[i])
                         for i in applying if i < len(step_ns)]

    print(f"the running arm (plant model qarm4 wall clock 500 Hz, controller config/qarm4.yaml "
          f"{' '.join(args.controller_args)}), {args.rounds} rounds of {len(CHANGES)} separate set_parameters "
          f"calls; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after; logs in {folder}")
    quiet_command, quiet_step, quiet_reaction = [], [], []
    for round_index in range(args.rounds):
        calls = [c for c in caller.calls if c[0] == round_index]
        if not calls:
            continue
        # The quiet second before the round: from 1.2 s to 0.2 s before its first request.
        first = calls[0][2]
        quiet_command += list(gaps_in(command_ns, first - 1_200_000_000, first - 200_000_000))
        quiet_step += list(gaps_in(step_ns, first - 1_200_000_000, first - 200_000_000))
        quiet = (reaction_at >= first - 1_200_000_000) & (reaction_at <= first - 200_000_000)
        quiet_reaction += list(reaction_ns[quiet])
    print(f"  quiet (1 s before each round): gaps [ms] p50/max between commands {ms(quiet_command)}, "
          f"between steps {ms(quiet_step)}; reaction JointState -> step {ms(quiet_reaction)}, "
          f"p99 {np.percentile(np.array(quiet_reaction) * 1e-6, 99):.2f} ms")
    print("  per change, over the rounds (each figure: its p50/max over the rounds): call [ms]; longest gap [ms] "
          "between commands, between steps; longest reaction [ms]; plant states without a step; PWM 0 commands")
    for name, *_ in CHANGES:
        calls = [c for c in caller.calls if c[1] == name]
        command_gaps, step_gaps, reactions, call_ms, skipped, zeros = [], [], [], [], 0, 0
        for _, _, sent, replied, _, _ in calls:
            window = (sent, replied + WINDOW_AFTER_REPLY_NS)
            command_gaps.append(gaps_in(command_ns, *window).max(initial=0))
            step_gaps.append(gaps_in(step_ns, *window).max(initial=0))
            reactions.append(reaction_ns[(reaction_at >= window[0]) & (reaction_at <= window[1])].max(initial=0))
            call_ms.append(replied - sent)
            inside = (plant_ns >= window[0]) & (plant_ns <= window[1])
            skipped += sum(1 for stamp in state_rows[inside, 4].tolist() if stamp // 10_000 not in answered)
            zeros += int(command_rows[(command_ns >= window[0]) & (command_ns <= window[1]), 4].sum())
        print(f"    {name:15s} call {ms(call_ms)}; gap {ms(command_gaps)} (commands), {ms(step_gaps)} "
              f"(steps); reaction {ms(reactions)}; skipped states {skipped}; PWM 0 {zeros}")
    if applying_reaction:
        print(f"  reaction of the step that applied each change [ms]: p50/max {ms(applying_reaction)}, "
              f"over {len(applying_reaction)} changes")
    all_windows = [(c[2], c[3] + WINDOW_AFTER_REPLY_NS) for c in caller.calls]
    longest = max((gaps_in(command_ns, *w).max(initial=0) for w in all_windows), default=0)
    print(f"  all {len(caller.calls)} calls: longest command gap {longest * 1e-6:.2f} ms; refused "
          f"{len(refused)}{' ' + str(refused[:2]) if refused else ''}; applied by the controller {applied}; "
          f"state timeouts {len(timeouts)} {timeouts[:5]}")
    if built:
        print(f"  the controller's parameter callback (validate, build the core) per change [ms]: median "
              f"{statistics.median(built):.2f}, max {max(built):.2f}")
    total_zero = int(command_rows[:, 4].sum())
    print(f"  whole run: {len(command_ns)} commands ({total_zero} PWM 0), {len(step_ns)} steps, {len(plant_ns)} plant "
          f"states; longest command gap {np.diff(command_ns).max() * 1e-6 if len(command_ns) > 1 else math.nan:.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("callback", "nodes", "both"), default="both")
    parser.add_argument("--params-file", default="config/qarm4.yaml", help="callback part: the controller's file")
    parser.add_argument("--repeats", type=int, default=20, help="callback part: changes of eta")
    parser.add_argument("--rounds", type=int, default=10, help="nodes part: rounds of seven changes")
    parser.add_argument("--spacing", type=float, default=1.5, help="[s] nodes part: between rounds")
    parser.add_argument("--warmup", type=float, default=4.0, help="[s] nodes part: tracking before the first round")
    parser.add_argument("--controller-command", nargs="+", default=None,
                        help="nodes part: run this instead of the controller executable (before/after: e.g. "
                             "another checkout's .venv/bin/controller)")
    parser.add_argument("--controller-args", nargs="*", default=[],
                        help="nodes part: more ROS arguments for the controller, e.g. -p state_batch:=1")
    args = parser.parse_args()
    if args.part in ("callback", "both"):
        callback_part(args.params_file, args.repeats)
    if args.part in ("nodes", "both"):
        nodes_part(args)


if __name__ == "__main__":
    main()
