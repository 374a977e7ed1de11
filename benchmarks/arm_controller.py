"""Benchmark: one sample of the 4-joint controller (model + estimator + law), p50 to max.

    .venv/bin/python benchmarks/arm_controller.py
    .venv/bin/python benchmarks/arm_controller.py --steps 20000 --kernel laplacian

What is timed is `ControllerCore.step` as the controller node calls it (one call per sample,
the weights carried from call to call, dt passed), for the coupled QArm controller
(`model: urdf`, joints base, shoulder, arm, wrist: Pinocchio on urdf/qarm.urdf) on realistic
inputs: the measurements and references of a closed-loop run on the arm twin
(`sim_plant.arm.ArmTwin`, config/qarm4.yaml, quantised encoder), a sine of 0.3 rad and 2 s on
every joint, with config/qarm4.yaml's controller, which tracks it through the nodes
(test/test_arm_nodes.py). The run is
made first (untimed), then replayed through fresh controllers, which repeat it exactly.

Timed in the same run, call by call in turn (`--block`), so that the machine's changing load
falls on all of them alike:
- the 4-joint step as the law computes it (`control_law.control_torque`: the model's `torque`,
  u = M^ a + bias^ by one inverse-dynamics pass, when the model has one);
- the same controller with a model that offers only inertia and drift_acceleration, so the law
  takes u = M^ (−f^ + a) (CRBA, ABA and a matrix product): the form before issue 10;
- the single-link study controller (one joint, `GravityLinks`, the study's sine trial on the
  simulated joint of config/study.yaml): the ratio anchor, whatever the machine's speed.
Calls over 1 ms are counted apart: the process was descheduled (other jobs), not computing.

Then the breakdown of the 4-joint step, each part on the inputs the step gives it, interleaved
call by call with the step itself (p50): inertia M(q), bias (RNEA at q'' = 0), drift f (ABA),
torque M a + bias (RNEA), the estimator's features, estimate and adapt, and the rest (errors,
law, PWM, bounds, the result tuple) = step − model − estimator. Printed first: the share of
samples whose weights sit on the ball ‖w‖ = μ, where adapt takes its (dearer) projection branch.

Each call is timed by a pair of time.perf_counter_ns() (its own cost, printed, is in every
figure). Garbage collection: collected, frozen and disabled while timing; the node freezes the
start-up objects and collects the young generation rarely (ros.runner.collect_for_hot_loop;
that pause is benchmarks/gc_pause.py's subject). The load average at start and end is printed:
the machine is shared, and p99 and max follow its load. Target of issue 10: p99 < 150 µs.
ROS-free; asserts nothing.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rbf_controller.core.config import ControllerConfig, build_controller  # noqa: E402
from rbf_controller.core.kernels import KERNEL_NAMES  # noqa: E402
from rbf_controller.core.trajectories import ReferenceConfig, sample  # noqa: E402
from rbf_controller.paths import config_file  # noqa: E402
from rbf_controller.study.config import StudyConfig  # noqa: E402
from sim_plant.arm import ArmConfig, ArmTwin  # noqa: E402
from sim_plant.joint import SimulatedJoint  # noqa: E402

ARM_JOINTS = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint")
ARM_REFERENCE = ReferenceConfig("sine", amplitude=0.3, period=2.0)  # [rad], [s], as test_arm_nodes
TARGET_P99_US = 150.0


class DriftOnly:
    """The nominal model without `torque`: the law falls back to u = M^ (−f^ + a), the form before
    issue 10. The wrapped model's bound methods, so no extra call per use."""

    def __init__(self, model) -> None:
        self.coupled = model.coupled
        self.inertia = model.inertia
        self.drift_acceleration = model.drift_acceleration


class Inputs:
    """One recorded run: per sample q, q', q_d, q_d', q_d'' as contiguous rows, shape (n,) each."""

    def __init__(self, q, q_dot, q_ref, qd_ref, qdd_ref) -> None:
        self.columns = [np.ascontiguousarray(a) for a in (q, q_dot, q_ref, qd_ref, qdd_ref)]
        # Row views made before timing: indexing a 2-D array inside the timed call would add a
        # view's allocation the node does not make (it gets fresh arrays from its decoder).
        self.rows = list(zip(*(list(a) for a in self.columns)))

    def __len__(self) -> int:
        return len(self.rows)


def arm_controller_config(kernel: str) -> ControllerConfig:
    """config/qarm4.yaml's controller (the one that tracks the sine through the nodes in
    test/test_arm_nodes.py), with `kernel`."""
    return ControllerConfig.from_params_file(config_file("qarm4.yaml"), kernel=kernel)


def arm_run(kernel: str, samples: int) -> Inputs:
    """The closed loop on the arm twin: what the driver measured and the reference, per sample."""
    arm = ArmConfig.from_params_file(config_file("qarm4.yaml"))
    twin = ArmTwin(arm)
    core = build_controller([arm_controller_config(kernel)])
    reference = [np.repeat(r[:, None], len(ARM_JOINTS), axis=1)
                 for r in sample(ARM_REFERENCE, np.arange(samples) * core.dt)]
    q, q_dot = np.empty((samples, len(ARM_JOINTS))), np.empty((samples, len(ARM_JOINTS)))
    state, weights = twin.initial_state(), core.estimator.initial_weights()
    for k in range(samples):
        measured = twin.measure(state)
        q[k], q_dot[k] = measured.position, measured.velocity
        weights, out = core.step(weights, measured.position, measured.velocity, *(r[k] for r in reference), core.dt)
        state = twin.step(state, out.pwm)
    return Inputs(q, q_dot, *reference)


def single_link_run(kernel: str, samples: int):
    """The study's sine trial on its simulated joint: (controller config, recorded inputs)."""
    study = StudyConfig.from_file(config_file("study.yaml"))
    trial = next(t for t in study.trials() if t.reference_name == "sine" and t.kernel == kernel)
    plant = SimulatedJoint(study.plant)
    core = build_controller([trial.controller])
    reference = [r[:, None] for r in sample(trial.reference, np.arange(samples) * core.dt)]
    q, q_dot = np.empty((samples, 1)), np.empty((samples, 1))
    state, weights = plant.initial_state(), core.estimator.initial_weights()
    for k in range(samples):
        measured = plant.measure(state)
        q[k], q_dot[k] = measured.position, measured.velocity
        weights, out = core.step(weights, measured.position, measured.velocity, *(r[k] for r in reference), core.dt)
        state = plant.step(state, out.pwm)
    return trial.controller, Inputs(q, q_dot, *reference)


class Timed:
    """A controller replaying `inputs`, one step per call, each call's duration recorded [ns]."""

    def __init__(self, label: str, core, inputs: Inputs, warmup: int) -> None:
        self.label, self.core, self.inputs, self.warmup = label, core, inputs, warmup
        self.weights = core.estimator.initial_weights()
        self.next = 0
        self.durations = [0] * (len(inputs) - warmup)

    def run(self, count: int, timed: bool = True) -> None:
        step, dt, rows, durations, clock = self.core.step, self.core.dt, self.inputs.rows, self.durations, \
            time.perf_counter_ns
        weights = self.weights
        for k in range(self.next, min(self.next + count, len(rows))):
            q, q_dot, q_ref, qd_ref, qdd_ref = rows[k]
            started = clock()
            weights, _ = step(weights, q, q_dot, q_ref, qd_ref, qdd_ref, dt)
            finished = clock()
            if timed:
                durations[k - self.warmup] = finished - started
        self.next = min(self.next + count, len(rows))
        self.weights = weights

    def microseconds(self) -> np.ndarray:
        return np.array(self.durations) * 1e-3


def interleaved(controllers: list[Timed], steps: int, block: int) -> None:
    """`steps` timed steps of each controller, `block` at a time, the first turn rotating. With
    block 1, consecutive calls of the controllers see the same machine (on this 2-CPU machine the
    other jobs change a call's cost by a third within milliseconds; blocks of 500 steps gave ratios
    that moved by 20 % from run to run, single steps by 1-3 %)."""
    for turn in range(-(-steps // block)):
        first = turn % len(controllers)
        for controller in controllers[first:] + controllers[:first]:
            controller.run(block)


def breakdown(core, inputs: Inputs, warmup: int, limit: int) -> dict[str, float]:
    """p50 [µs] of each part of the 4-joint step and of the step itself, interleaved call by call
    over the timed inputs (at most `limit`), each part on the inputs the step gives it."""
    model, estimator, lam, dt = core.model, core.estimator, core.lam, core.dt
    rows = inputs.rows[:warmup + limit]
    # The parts' own inputs, as the step computes them (the weights along the same run).
    weights, steps = estimator.initial_weights(), []
    for row in rows:
        q, q_dot, q_ref, qd_ref, qdd_ref = row
        error_rate = q_dot - qd_ref
        combined = error_rate + lam * (q - q_ref)
        phi = estimator.features(combined)
        acceleration = qdd_ref - estimator.estimate(weights, phi) - lam * (error_rate + combined)
        steps.append(((q,), (q, q_dot), (q, q_dot), (q, q_dot, acceleration), (combined,), (weights, phi),
                      (weights, combined, phi, dt), (weights, *row, dt)))  # in the order of `parts`
        weights, _ = core.step(weights, *row, dt)
    parts = {
        "inertia M(q) (CRBA)": model.inertia,
        "bias (RNEA, q'' = 0)": model.bias,
        "drift f = M^-1 (h - k) (ABA)": model.drift_acceleration,
        "torque M a + bias (RNEA)": getattr(model, "torque", None),
        "estimator: features": estimator.features,
        "estimator: estimate": estimator.estimate,
        "estimator: adapt": estimator.adapt,
        "step": core.step,
    }
    calls = [(name, call, slot) for slot, (name, call) in enumerate(parts.items()) if call is not None]
    durations = {name: [] for name, _, _ in calls}
    clock = time.perf_counter_ns
    for k, arguments in enumerate(steps):
        first = k % len(calls)
        for name, call, slot in calls[first:] + calls[:first]:
            started = clock()
            call(*arguments[slot])
            finished = clock()
            if k >= warmup:
                durations[name].append(finished - started)
    return {name: float(np.median(values)) * 1e-3 for name, values in durations.items()}


def on_the_ball(core, inputs: Inputs) -> np.ndarray:
    """Per joint, the share of samples whose weights end on the ball ‖w‖ = μ (where the
    estimator's adapt takes its projection branch)."""
    weights, count = core.estimator.initial_weights(), np.zeros(core.estimator.n_joints)
    for row in inputs.rows:
        weights, out = core.step(weights, *row, core.dt)
        count += out.weight_norm >= core.estimator.mu * (1.0 - 1e-9)
    return count / len(inputs)


def timer_cost_us(repeats: int = 20_000) -> float:
    clock = time.perf_counter_ns
    durations = []
    for _ in range(repeats):
        started = clock()
        durations.append(clock() - started)
    return float(np.median(durations)) * 1e-3


def percentiles(values: np.ndarray) -> tuple[float, float, float, float]:
    p50, p99, p999 = np.percentile(values, [50.0, 99.0, 99.9])
    return float(p50), float(p99), float(p999), float(values.max())


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg()) + f" (1, 5, 15 min; {os.cpu_count()} CPUs)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000, help="timed steps per controller (default 50000)")
    parser.add_argument("--warmup", type=int, default=2_000, help="untimed steps first (default 2000)")
    parser.add_argument("--block", type=int, default=1,
                        help="steps of one controller before the next one's turn (default 1)")
    parser.add_argument("--kernel", choices=[k for k in KERNEL_NAMES if k != "none"], default="gaussian")
    options = parser.parse_args()
    print(f"load average at start: {load_average()}")

    samples = options.warmup + options.steps
    started = time.perf_counter()
    arm_inputs = arm_run(options.kernel, samples)
    single_config, single_inputs = single_link_run(options.kernel, samples)
    print(f"inputs: {samples:,} samples of closed loop on the arm twin (config/qarm4.yaml, sine "
          f"{ARM_REFERENCE.amplitude} rad / {ARM_REFERENCE.period} s on every joint) and on the study's joint "
          f"(sine trial), kernel {options.kernel}; recorded in {time.perf_counter() - started:.1f} s")

    arm_config = arm_controller_config(options.kernel)
    law = build_controller([arm_config])
    before = build_controller([arm_config])
    before.model = DriftOnly(before.model)
    ball = on_the_ball(law, arm_inputs)
    print("samples whose weights sit on the ball ‖w‖ = μ (adapt projects), per joint: "
          + ", ".join(f"{joint} {share:.0%}" for joint, share in zip(ARM_JOINTS, ball)))
    controllers = [
        Timed("4 joints, as the law computes it", law, arm_inputs, options.warmup),
        Timed("4 joints, u = M^ (-f^ + a) (before)", before, arm_inputs, options.warmup),
        Timed("1 joint, single link (the study's)", build_controller([single_config]), single_inputs, options.warmup),
    ]
    for controller in controllers:
        controller.run(options.warmup, timed=False)

    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        interleaved(controllers, options.steps, options.block)
        parts = breakdown(law, arm_inputs, options.warmup, min(options.steps, 20_000))
        timer = timer_cost_us()
    finally:
        gc.enable()
        gc.unfreeze()

    figures = {c.label: percentiles(c.microseconds()) for c in controllers}
    print(f"\nControllerCore.step, {options.steps:,} timed calls each after {options.warmup:,} warm-up, interleaved "
          f"{options.block} at a time, gc disabled [µs]  (timer pair: {timer:.2f} µs, included)")
    print(f"  {'':38s} {'p50':>7s} {'p99':>7s} {'p99.9':>7s} {'max':>8s}  calls > 1 ms (descheduled)")
    for controller in controllers:
        p50, p99, p999, peak = figures[controller.label]
        print(f"  {controller.label:38s} {p50:7.1f} {p99:7.1f} {p999:7.1f} {peak:8.1f}  "
              f"{np.count_nonzero(controller.microseconds() > 1000.0)}")
    law_figures, before_figures, single_figures = figures.values()
    print(f"  4 joints / 1 joint:   p50 {law_figures[0] / single_figures[0]:.2f}, "
          f"p99 {law_figures[1] / single_figures[1]:.2f}")
    print(f"  as computed / before: p50 {law_figures[0] / before_figures[0]:.3f}, "
          f"p99 {law_figures[1] / before_figures[1]:.3f}")
    verdict = "met" if law_figures[1] < TARGET_P99_US else "NOT met"
    print(f"  target p99 < {TARGET_P99_US:.0f} µs (issue 10): {verdict} ({law_figures[1]:.1f} µs)")

    print("\nbreakdown of the 4-joint step: each part on the step's inputs, interleaved call by call "
          "(p50, timer pair subtracted) [µs]:")
    in_step = {"torque M a + bias (RNEA)", "estimator: features", "estimator: estimate", "estimator: adapt"}
    if "torque M a + bias (RNEA)" not in parts:  # a model without torque: the law's other form
        in_step ^= {"torque M a + bias (RNEA)", "inertia M(q) (CRBA)", "drift f = M^-1 (h - k) (ABA)"}
    net = {name: value - timer for name, value in parts.items()}
    for name, value in net.items():
        print(f"  {name:40s} {value:6.1f}{'  <- in the step' if name in in_step else ''}")
    model_cost = sum(v for n, v in net.items() if n in in_step and not n.startswith("estimator"))
    estimator_cost = sum(v for n, v in net.items() if n.startswith("estimator"))
    print(f"  step {net['step']:.1f} = model {model_cost:.1f} + estimator {estimator_cost:.1f} + rest "
          f"{net['step'] - model_cost - estimator_cost:.1f} (errors, law, PWM, bounds, result)")
    print(f"\nload average at end: {load_average()}")


if __name__ == "__main__":
    main()
