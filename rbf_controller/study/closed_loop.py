"""The kernel study's offline closed loops: the core controller against the simulated joint or arm.

No ROS here. Two plants (the study file's `model`, `config.StudyConfig`):

- `single_link` (config/study.yaml): trials are independent, so they are simulated side by side
  as lanes of one vectorised controller bank and one plant with as many copies: the arithmetic
  of each lane is exactly that of a single trial (same operations, same order, same noise), only
  numpy's per-call overhead is shared. That is what makes the 12 × 31,000 steps take seconds;
  compiled (`compiled_loop`, numba: the same lane-wise arithmetic, bit for bit) about 0.12 s.
- `qarm4` (config/study_qarm4.yaml): the 4-DOF MuJoCo twin (`sim_plant.arm`) against the coupled
  controller. Neither stacks into lanes: the nominal model is one Pinocchio call per arm state and
  the twin one MjData per arm (MuJoCo's batched `rollout` takes open-loop controls, not a feedback
  law). So each trial is one loop, and trials run in parallel worker processes, one per core
  (`simulate_arm`); a trial's numbers do not depend on which worker ran it.

Timing convention (the same as the nodes' lock-step mode): at t_k = k·dt the plant is measured,
the controller computes PWM_k from that measurement and the reference at t_k, and the plant
holds PWM_k over [t_k, t_k + dt).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from sim_plant.joint import PlantConfig, SimulatedJoint

from rbf_controller.core.config import build_controller
from rbf_controller.core.control_law import ControlStep
from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.state_layout import STAMP_FIELD, STATE_FIELDS
from rbf_controller.core.trace import Trace
from rbf_controller.core.trajectories import sample
from rbf_controller.core.validation import ConfigError
from rbf_controller.core.velocity import FilteredDifference
from rbf_controller.study import compiled_loop

if TYPE_CHECKING:
    from rbf_controller.study.config import Trial


# What the offline trial records per step, by name: the measurement and the step's outputs.
_MEASURED = ("position", "velocity")
_STEP_OUTPUTS = tuple(name for name in STATE_FIELDS if name in ControlStep._fields)


def simulate(trials: Sequence[Trial], plant_config: PlantConfig | Sequence[PlantConfig], samples: int,
             progress: Callable[[int, int], None] | None = None,
             velocity_cutoff_hz: float | None = None, compiled: bool | None = None) -> list[Trace]:
    """Run `trials` side by side for `samples` control periods; one Trace per trial, in order.

    `plant_config`: one PlantConfig for every trial, or a sequence with one per trial (in the
    order of `trials`; `SimulatedJoint.bank`: each lane's numbers are then those of its trial
    simulated alone on its plant).

    Each Trace holds every field of the controller's state (`state_layout.STATE_FIELDS`), one
    (samples,) array each, as the controller node publishes them: stamp = k·dt [s], the
    reference and its velocity, the position and velocity the controller saw, and its outputs.
    It is labelled by `Trial.trace_labels`; its origin is the Trial.

    `progress(done, total)` is called every 5 % of the samples. With `velocity_cutoff_hz` the
    controller does not see the plant's velocity but estimates it from the measured positions
    (`core.velocity.FilteredDifference`), as the controller node does for a position-only driver;
    the recorded velocity is then that estimate.

    `compiled`: None runs the loop compiled (`compiled_loop`: the same numbers, bit for bit, about
    20× faster) where it can (`compiled_loop.available()` and `supports`), else in numpy; False
    always in numpy; True compiled or ConfigError.
    """
    # Lanes are ordered by kernel so that each kernel is evaluated on one contiguous block.
    order = sorted(range(len(trials)), key=lambda i: KERNEL_NAMES.index(trials[i].kernel))
    lanes = [trials[i] for i in order]
    core = build_controller([t.controller for t in lanes])
    if isinstance(plant_config, PlantConfig):
        plant = SimulatedJoint(plant_config, lanes=len(lanes))
    else:
        plant_configs = list(plant_config)
        if len(plant_configs) != len(trials):
            raise ConfigError(f"simulate: {len(plant_configs)} plant configs for {len(trials)} trials; "
                              "give one for all or one per trial")
        plant = SimulatedJoint.bank([plant_configs[i] for i in order])
    dt = core.dt
    time = np.arange(samples) * dt
    reference_samples = [sample(t.reference, time) for t in lanes]
    ref_position, ref_velocity, ref_acceleration = (
        np.ascontiguousarray(np.stack([r[j] for r in reference_samples], axis=1)) for j in range(3)
    )
    # Lane-major: each Trace takes its row as it is (Trace copies only arrays that are writeable).
    log = {name: np.empty((len(lanes), samples)) for name in (*_MEASURED, *_STEP_OUTPUTS)}
    estimator = FilteredDifference(velocity_cutoff_hz) if velocity_cutoff_hz is not None else None
    report_every = max(1, samples // 20)
    if compiled is not False and compiled_loop.supports(core, plant) and compiled_loop.available():
        compiled_loop.run(core, plant, ref_position, ref_velocity, ref_acceleration, log, estimator, progress,
                          report_every)
    elif compiled:
        raise ConfigError("simulate: the compiled loop is not available here or does not cover this bank "
                          "(see rbf_controller.study.compiled_loop)")
    else:
        _numpy_loop(core, plant, ref_position, ref_velocity, ref_acceleration, log, estimator, progress, report_every)
    traces: list[Trace | None] = [None] * len(trials)
    by_lane = {"reference": np.stack([r[0] for r in reference_samples]),
               "reference_velocity": np.stack([r[1] for r in reference_samples]), **log}
    time.flags.writeable = False
    for values in by_lane.values():
        values.flags.writeable = False
    for lane, index in enumerate(order):
        trial = trials[index]
        recorded = {STAMP_FIELD: time, **{name: values[lane] for name, values in by_lane.items()}}
        traces[index] = Trace({name: recorded[name] for name in STATE_FIELDS}, origin=trial, **trial.trace_labels())
    return traces


def _numpy_loop(core, plant, ref_position, ref_velocity, ref_acceleration, log, estimator, progress,
                report_every) -> None:
    """`simulate`'s closed loop in numpy: fills `log` ({name: (lanes, samples)})."""
    dt = core.dt
    samples, lanes = ref_position.shape
    state = plant.initial_state()
    weights = core.estimator.initial_weights()
    velocity_state = estimator.initial_state(lanes) if estimator is not None else None
    for k in range(samples):
        measured = plant.measure(state)
        velocity = measured.velocity
        if estimator is not None:
            velocity_state, velocity = estimator.update(velocity_state, measured.position, dt)
        weights, out = core.step(weights, measured.position, velocity,
                                 ref_position[k], ref_velocity[k], ref_acceleration[k])
        log["position"][:, k] = measured.position
        log["velocity"][:, k] = velocity
        for name in _STEP_OUTPUTS:
            log[name][:, k] = getattr(out, name)
        state = plant.step(state, out.pwm)
        if progress is not None and (k + 1) % report_every == 0:
            progress(k + 1, samples)


def simulate_arm(trials: Sequence[Trial], arm_config, samples: int,
                 progress: Callable[[int, int], None] | None = None, workers: int | None = None) -> list[Trace]:
    """Run `trials` of the coupled controller against the arm twin (`sim_plant.arm.ArmTwin`,
    `arm_config`) for `samples` control periods each; one Trace per trial and controlled joint,
    trial-major, with the fields and labels of `simulate`'s.

    The timing convention is `simulate`'s; the twin gets PWM 0 on a joint the controller does not
    control, as the plant node does for `command_joints`. Trials run in `workers` processes
    (default: one per core, at most one per trial); `progress(done, total)` counts finished trials.
    """
    trials = list(trials)
    workers = min(len(trials), workers or os.cpu_count() or 1)
    jobs = [(trial, arm_config, samples) for trial in trials]
    traces: list[Trace] = []
    if workers < 2:
        runs = map(_arm_trial, jobs)
    else:
        # Forked workers start at once with everything imported; a process with other threads (a DDS
        # participant, say) is not forked, since fork copies their locks (as report.figures).
        start = "fork" if threading.active_count() == 1 else "spawn"
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(start))
        runs = pool.map(_arm_trial, jobs)
    try:
        for done, (trial, recorded) in enumerate(zip(trials, runs), start=1):
            for joint in range(trial.controller.n_joints):
                traces.append(Trace({name: recorded[name][:, joint] for name in STATE_FIELDS}, origin=trial,
                                    **trial.trace_labels(joint)))
            if progress is not None:
                progress(done, len(trials))
    finally:
        if workers >= 2:
            pool.shutdown(cancel_futures=True)
    return traces


def _arm_trial(job) -> dict[str, np.ndarray]:
    """One arm trial: {state field: (samples, n_joints)} as the controller node would record it."""
    from sim_plant.arm import ArmTwin  # MuJoCo only for the arm

    trial, arm_config, samples = job
    core = build_controller([trial.controller])
    twin = ArmTwin(arm_config)
    controlled = np.array([arm_config.joint_names.index(name) for name in trial.controller.joints])
    dt = core.dt
    time = np.arange(samples) * dt
    waves = [sample(reference, time) for reference in trial.joint_references]
    ref_position, ref_velocity, ref_acceleration = (
        np.ascontiguousarray(np.stack([wave[j] for wave in waves], axis=1)) for j in range(3))
    log = {name: np.empty((samples, len(controlled))) for name in (*_MEASURED, *_STEP_OUTPUTS)}
    state = twin.initial_state()
    weights = core.estimator.initial_weights()
    pwm = np.zeros(twin.n_joints)
    for k in range(samples):
        measured = twin.measure(state)
        position, velocity = measured.position[controlled], measured.velocity[controlled]
        weights, out = core.step(weights, position, velocity, ref_position[k], ref_velocity[k], ref_acceleration[k])
        log["position"][k] = position
        log["velocity"][k] = velocity
        for name in _STEP_OUTPUTS:
            log[name][k] = getattr(out, name)
        pwm[controlled] = out.pwm
        state = twin.step(state, pwm)
    # Stamped as the nodes stamp a lock-step sample (the plant's integer ns of k·dt, read back in
    # seconds), so that the step metrics' times, and with them the tables, equal the node run's to
    # the last digit. (The single link's offline stamps stay k·dt: its pinned numbers predate this.)
    stamps = np.round(time * 1e9) * 1e-9
    return {STAMP_FIELD: np.repeat(stamps[:, None], len(controlled), axis=1), "reference": ref_position,
            "reference_velocity": ref_velocity, **log}
