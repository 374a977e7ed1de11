"""The kernel study through the one-process hardware loop, on the HIL emulator's lock-step clock.

For each trial, in this process or in worker processes (`run_trials`' workers): a fresh emulated
qarm_usb board (lock-step clock; the study's plant: the single link on its joint, or with model
qarm4 the arm twin), a `QArmBoard` with the controlled joints in PWM mode, the
driver's `DriverSafety`, and `HilControlLoop` (nodes/hil_loop.py: `ControlLoop` between task_read
and write). The trial's reference is the `reference` node's trajectory (the same wave samples,
serialized as the node publishes it) handed to the controller's reference loader in process; no
DDS anywhere. The controller_state rows the loop hands out make the trial's Trace, so the tables
come from the pipeline of every other study (`study.results`).

What makes the tables equal the offline study's to the last digit: the emulator's sample k is
the plant code's own numbers (sim_plant.joint or sim_plant.arm, the same noise), the controller is the same
`ControlLoop` step, its stamps are k / rate_hz in integer ns (exact at 500 Hz, so the measured
interval is the control period and the reference is sampled at its points), and the recorded
stamp is the offline study's: k · dt for the single link, the nodes' integer ns in seconds for
the arm. No ROS import.
"""

from __future__ import annotations

import multiprocessing
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from rbf_controller.core.state_layout import STATE_FIELDS
from rbf_controller.core.trace import Trace
from rbf_controller.core.trajectories import phase_lagged, wave_samples
from rbf_controller.hardware.qarm_board import QArmBoard
from rbf_controller.hardware.safety import DriverSafety
from rbf_controller.nodes.control_loop import LoopOptions
from rbf_controller.nodes.hil_loop import HilControlLoop
from rbf_controller.study.config import StudyConfig, Trial
from rbf_controller.wire.trajectory_cdr import serialize_trajectory

STUDY_BOARD = "study"  # the emulated board's identifier for the study's trials
STATE_BATCH = 20  # steps per batch of controller_state rows (as the node study's)
# The driver's defaults (qarm_driver's parameters)
COMMAND_TIMEOUT, LIMIT_MARGIN, TEMPERATURE_LIMIT = 0.02, 0.05, 70.0


class TrialLogger:
    """A logger-like object for the loop: warnings and errors kept (and printed unless quiet)."""

    def __init__(self, prefix: str, quiet: bool) -> None:
        self.prefix, self.quiet = prefix, quiet
        self.warnings: list[str] = []

    def info(self, text: str, **_: object) -> None:
        pass

    def warning(self, text: str, **_: object) -> None:
        self.warnings.append(text)
        if not self.quiet:
            print(f"  {self.prefix}: {text}", file=sys.stderr, flush=True)

    error = fatal = warning


def reference_payload(study: StudyConfig, trial: Trial) -> bytes:
    """The serialized JointTrajectory the `reference` node publishes for `trial` (its wave at
    k · dt over the study's duration, header stamp zero)."""
    joints = trial.controller.joints
    lags = trial.phase_lags or (0.0,) * len(joints)
    samples = wave_samples(phase_lagged(trial.reference, lags), study.duration, trial.controller.dt)
    return serialize_trajectory(joints, *samples)


def run_trial(study: StudyConfig, trial: Trial, quiet: bool = True) -> list[Trace]:
    """One trial on a fresh emulated board: one Trace per controlled joint."""
    return _traces(trial, _recorded((study, trial, quiet)))


def _traces(trial: Trial, recorded: np.ndarray) -> list[Trace]:
    return [Trace({name: recorded[:, j, i].copy() for i, name in enumerate(STATE_FIELDS)}, origin=trial,
                  **trial.trace_labels(j)) for j in range(trial.controller.n_joints)]


def _recorded(job) -> np.ndarray:
    """One trial's controller_state rows, (samples, n_joints, F)."""
    study, trial, quiet = job
    from sim_plant.hil_api import load_hil

    hil = load_hil("emulator")
    joints = trial.controller.joints
    if study.model == "qarm4":
        settings = hil.BoardSettings(backing="qarm4", clock="lockstep", plant=study.plant)
    else:
        settings = hil.BoardSettings(backing="single_link", clock="lockstep", plant=study.plant,
                                     single_link_joint=joints[0])
    hil.register_board(STUDY_BOARD, settings)
    board = QArmBoard(hil, STUDY_BOARD, pwm_joints=joints, rate_hz=trial.controller.rate_hz)
    safety = DriverSafety.for_qarm(board.pwm_joints, command_timeout=COMMAND_TIMEOUT, limit_margin=LIMIT_MARGIN,
                                   temperature_limit=TEMPERATURE_LIMIT)
    samples = study.samples
    recorded = np.zeros((samples, len(joints), len(STATE_FIELDS)))
    filled = [0]

    def keep(rows: np.ndarray) -> None:
        recorded[filled[0]:filled[0] + len(rows)] = rows
        filled[0] += len(rows)

    logger = TrialLogger(trial.name, quiet)
    loop = HilControlLoop(board, safety, trial.controller, LoopOptions(state_batch=STATE_BATCH), lambda: logger,
                          lockstep=True, on_state_rows=keep, stamp_grid=study.model == "single_link")
    try:
        loop.submit_reference(reference_payload(study, trial))
        if not loop.wait_for_reference():
            raise RuntimeError(f"{trial.name}: the reference was not decoded: {'; '.join(logger.warnings)}")
        board.start()
        loop.run(samples)
        loop.finish()
    finally:
        failed = loop.close()
    if failed:
        raise RuntimeError(f"{trial.name}: closing the board failed: {'; '.join(failed)}")
    if filled[0] != samples:
        raise RuntimeError(f"{trial.name}: {filled[0]} of {samples} steps computed ({'; '.join(logger.warnings)})")
    return recorded


def run_trials(study: StudyConfig, quiet: bool = True, progress: Callable[[int, int, float], None] | None = None,
               workers: int = 1) -> list[Trace]:
    """Every trial of `study` (reference-major, as `StudyConfig.trials`): trial-major Traces;
    `progress(done, total, seconds)` after each. `workers` > 1: that many worker processes, each
    running whole trials one after the other on its own emulated board (a trial's numbers do not
    depend on which process ran it); 1: all in this process, in sequence."""
    trials = study.trials()
    workers = max(1, min(workers, len(trials)))
    jobs = [(study, trial, quiet) for trial in trials]
    started = time.perf_counter()
    if workers == 1:
        runs = map(_recorded, jobs)
    else:
        # Forked workers start with everything imported; a process with other threads is not forked
        # (fork copies their locks), as study.closed_loop.simulate_arm.
        start = "fork" if threading.active_count() == 1 else "spawn"
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(start))
        runs = pool.map(_recorded, jobs)
    traces: list[Trace] = []
    try:
        for done, (trial, recorded) in enumerate(zip(trials, runs), 1):
            traces.extend(_traces(trial, recorded))
            if progress is not None:
                progress(done, len(trials), time.perf_counter() - started)
    finally:
        if workers > 1:
            pool.shutdown(cancel_futures=True)
    return traces
