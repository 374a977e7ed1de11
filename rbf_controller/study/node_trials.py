"""The kernel study through the real nodes: one set of processes per trial, talking over DDS.

For each trial the runner writes the exact parameter files it uses into `<out>/params/`, then
starts `recorder`, `reference`, `controller` and `plant` as separate processes, each with
`--params-file`. In lock-step (default) the plant is the clock: it waits until the controller
and the recorder subscribe to `joint_states`, advances one sample per command, and exits after
the trial's duration; then the others are stopped with SIGINT and the recorder finishes the bag.
With `realtime=True` the plant runs on the wall clock at 500 Hz and the trial lasts its duration
in real time.

Trials run `parallel` at a time, each in its own ROS domain (`domain_base + index`), so they never
see each other; every process gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.

A trial fails (`TrialFailed`, one line naming the trial and the reason) when a process exits
with a non-zero code or does not stop, and when its bag was not finished (no metadata.yaml): a
recorder that could not write its bag exits non-zero and says why in its log, and that line is
quoted. The first failure cancels the trials not started yet.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import yaml

from rbf_controller.core.naming import LOGS_FOLDER, bag_folder, parameter_file
from rbf_controller.paths import config_file
from rbf_controller.ros.environment import STUDY_DOMAIN_BASE, use_default_fastdds_profile
from rbf_controller.study.config import StudyConfig, Trial

# The controller's state holds everything the metrics and figures need (reference, position,
# velocity, e, s, d^, ‖w‖, u, PWM) once per step; joint_states and joint_pwm_cmd repeat part of it
# and would triple the recorder's load, so a study bag holds these (add more with `topics`).
RECORDED_TOPICS = {
    "controller_state": "std_msgs/msg/Float64MultiArray",
    "reference": "trajectory_msgs/msg/JointTrajectory",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
# Steps per controller_state message: one publication and one recorded message per 20 steps
# instead of per step (the publication is the costliest part of a lock-step, with DDS's own work).
STATE_BATCH = 20
STOP_TIMEOUT = 20.0  # [s] for a node to exit after SIGINT before it is killed


class TrialFailed(RuntimeError):
    """A trial did not complete; the message says which process failed and how."""


@dataclass
class TrialResult:
    trial: Trial
    bag: Path
    wall_seconds: float
    steps: int


def executable(name: str) -> str:
    """The package's executable `name`, next to the running interpreter (the venv's bin/)."""
    beside = Path(sys.executable).parent / name
    found = str(beside) if beside.exists() else shutil.which(name)
    if not found:
        raise FileNotFoundError(f"executable {name!r} not found beside {sys.executable} or on PATH")
    return found


DISCOVERY_PROFILE = "fastdds_discovery.xml"  # in config/: faster discovery for the trials' nodes


def ros_environment(domain_id: int) -> dict:
    """The environment of a trial's nodes: this process's, on the loopback interface only, in
    `domain_id`, and with config/fastdds_discovery.xml as Fast DDS's default profile unless the
    user chose one (the file says why)."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    use_default_fastdds_profile(env, str(config_file(DISCOVERY_PROFILE)))
    # Unbuffered output, so a failing node's last words reach its log before it is killed.
    env["PYTHONUNBUFFERED"] = "1"
    return env


def arm_config_file(study: StudyConfig, params_file: Path) -> Path | None:
    """With model qarm4, write the study's arm twin parameters (the plant file's with the study's
    changes, e.g. its payload) beside the trial's parameter file, as the plant's `arm_config`
    reads them; None for the single link, whose parameters are in the trial's file."""
    if study.model != "qarm4":
        return None
    path = params_file.with_suffix(".arm.yaml")
    values = {name: list(value) if isinstance(value, tuple) else value
              for name, value in dataclasses.asdict(study.plant).items()}
    path.write_text(yaml.safe_dump({"plant": {"ros__parameters": values}}, sort_keys=False))
    return path


def trial_parameters(study: StudyConfig, trial: Trial, bag: Path, realtime: bool,
                     overrides: dict[str, dict] | None = None, arm_config: Path | None = None) -> dict:
    """The parameter file of one trial: one section per node, as `--params-file` takes it.

    `overrides` maps a node name to parameters that replace or add to its section. With model
    qarm4 the plant runs the arm twin of the file `arm_config` (`arm_config_file`)."""
    sim_time = not realtime
    reference = trial.reference
    if study.model == "qarm4":
        plant = {"model": "qarm4", "arm_config": str(arm_config)}
    else:
        plant = vars(study.plant)
    sections = {
        "controller": {"ros__parameters": {**trial.controller.as_parameters(), "use_sim_time": sim_time,
                                           "state_batch": STATE_BATCH}},
        "plant": {"ros__parameters": {
            **plant, "lockstep": not realtime, "duration": study.duration,
            "command_joints": list(trial.controller.joints),
            "wait_for_controller": True,  # real time: the trial starts when the controller listens
        }},
        "reference": {"ros__parameters": {
            "shape": reference.shape, "amplitude": reference.amplitude, "period": reference.period,
            "offset": reference.offset, "start_delay": reference.start_delay,
            "joints": list(trial.controller.joints), "mode": "trajectory", "duration": study.duration,
            # publishes once at start: it needs no clock (and /clock would cost it a callback each)
            "sample_period": trial.controller.dt,
            **({"phase_lags": list(trial.phase_lags)} if trial.phase_lags else {}),
        }},
        "recorder": {"ros__parameters": {
            "topics": list(RECORDED_TOPICS), "types": list(RECORDED_TOPICS.values()), "output": str(bag),
            "use_sim_time": sim_time,
        }},
    }
    for node, parameters in (overrides or {}).items():
        sections[node]["ros__parameters"].update(parameters)
    return sections


def _wait_for_line(log_path: Path, text: str, process: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in log_path.read_text():
        if process.poll() is not None:
            raise TrialFailed(f"{log_path.stem} exited with code {process.returncode} before it was ready "
                              f"(see {log_path})")
        if time.monotonic() > deadline:
            raise TrialFailed(f"{log_path.stem} not ready after {timeout:g} s (see {log_path})")
        time.sleep(0.05)


def recorder_failure_line(log_path: Path) -> str:
    """Why a recorder failed, from its log: its first error line that says what it could not do
    ("cannot write ...: [Errno 28] No space left on device; ..."), else its last ERROR or FATAL
    line; without the logger's prefix, "" if there is none."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    # "[ERROR] [1712345678.123] [recorder]: text" -> "text"
    errors = [line.split("]: ", 1)[-1].strip() for line in lines if line.startswith(("[ERROR]", "[FATAL]"))]
    return next((text for text in errors if text.startswith("cannot ")), errors[-1] if errors else "")


def check_recorder(trial_name: str, exit_code: int | None, bag: Path, log_path: Path) -> None:
    """Raise TrialFailed, in one line, unless the recorder stopped with code 0 and finished `bag`.

    `exit_code` is what `stop` returned (None: it had to be killed). The reason quoted is the
    recorder's own (`recorder_failure_line`), e.g. the write error that stopped it.
    """
    reason = recorder_failure_line(log_path)
    because = f": {reason}" if reason else ""
    if exit_code is None:
        raise TrialFailed(f"trial {trial_name}: recorder did not stop within {STOP_TIMEOUT:g} s of SIGINT{because} "
                          f"(see {log_path})")
    if exit_code != 0:
        raise TrialFailed(f"trial {trial_name}: recorder exited with code {exit_code}{because} (see {log_path})")
    if not (bag / "metadata.yaml").is_file():
        raise TrialFailed(f"trial {trial_name}: the recorder did not finish its bag ({bag} has no metadata.yaml)"
                          f"{because} (see {log_path})")


def stop(process: subprocess.Popen, timeout: float = STOP_TIMEOUT) -> int | None:
    """SIGINT `process` and wait for it; its exit code, or None if it had to be killed."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            return None
    return process.returncode


def run_trial(study: StudyConfig, trial: Trial, out: Path, domain_id: int, realtime: bool = False,
              timeout: float | None = None, overrides: dict[str, dict] | None = None) -> TrialResult:
    """Run one trial through the nodes; returns where its bag is. `overrides`: see trial_parameters."""
    bag = bag_folder(out, trial.name)
    if bag.exists():
        shutil.rmtree(bag)
    params_file = parameter_file(out, trial.name)
    logs_dir = out / LOGS_FOLDER
    for folder in (bag.parent, params_file.parent, logs_dir):
        folder.mkdir(parents=True, exist_ok=True)
    parameters = trial_parameters(study, trial, bag, realtime, overrides, arm_config_file(study, params_file))
    params_file.write_text(yaml.safe_dump(parameters, sort_keys=False))
    env = ros_environment(domain_id)
    processes: dict[str, subprocess.Popen] = {}
    logs = {}
    started = time.perf_counter()
    # A lock-step trial normally runs at over 1,000 steps/s; far slower means something hangs.
    timeout = timeout or (study.duration * (1.5 if realtime else 1.0) + 120.0)
    try:
        for name in ("recorder", "reference", "controller", "plant"):
            log_path = logs_dir / f"{trial.name}.{name}.log"
            logs[name] = open(log_path, "w")
            processes[name] = subprocess.Popen(
                [executable(name), "--ros-args", "--params-file", str(params_file)],
                stdout=logs[name], stderr=subprocess.STDOUT, env=env)
            if name == "controller":
                # The plant starts the trial as soon as the controller listens; the recorder
                # must already receive the controller's state then, or the bag would miss the
                # first samples (discovery can take longer than a short trial).
                _wait_for_line(logs_dir / f"{trial.name}.recorder.log", "publisher(s) matched on /controller_state",
                               processes["recorder"], 60.0)
        plant, recorder = processes["plant"], processes["recorder"]
        recorder_log = logs_dir / f"{trial.name}.recorder.log"
        deadline = time.monotonic() + timeout
        while plant.poll() is None:
            if recorder.poll() is not None:
                # A recorder stops by itself only when it cannot go on (a write error): the
                # trial is lost, so it is not run to its end.
                check_recorder(trial.name, recorder.returncode, bag, recorder_log)
                raise TrialFailed(f"trial {trial.name}: recorder exited before the trial ended (see {recorder_log})")
            if time.monotonic() > deadline:
                raise TrialFailed(f"trial {trial.name}: the plant did not finish within {timeout:.0f} s "
                                  f"(see {logs_dir})")
            time.sleep(0.05)
        if plant.returncode != 0:
            raise TrialFailed(f"trial {trial.name}: plant exited with code {plant.returncode} (see {logs_dir})")
        wall = time.perf_counter() - started
        for name in ("controller", "reference"):
            code = stop(processes[name])
            if code is None:
                raise TrialFailed(f"trial {trial.name}: {name} did not stop within {STOP_TIMEOUT:g} s of SIGINT")
            if code != 0:
                raise TrialFailed(f"trial {trial.name}: {name} exited with code {code} (see {logs_dir})")
        check_recorder(trial.name, stop(recorder), bag, recorder_log)
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.wait()
        for log in logs.values():
            log.close()
    return TrialResult(trial, bag, wall, study.samples)


def run_trials(study: StudyConfig, out: Path, *, realtime: bool = False, parallel: int = 3,
               domain_base: int = STUDY_DOMAIN_BASE, progress=None) -> list[TrialResult]:
    """All trials of `study`, `parallel` at a time; results in trial order."""
    trials = study.trials()
    parallel = 1 if realtime else max(1, parallel)  # real-time trials must not compete for the CPU
    results: list[TrialResult | None] = [None] * len(trials)

    def one(index: int) -> None:
        result = run_trial(study, trials[index], out, domain_base + index, realtime)
        results[index] = result
        if progress is not None:
            progress(result, sum(r is not None for r in results), len(trials))

    with ThreadPoolExecutor(parallel) as pool:
        futures = [pool.submit(one, i) for i in range(len(trials))]
        try:
            for future in futures:
                future.result()
        except BaseException:
            # One failed trial fails the study: the ones not started yet are not run (those
            # running finish first, as leaving the pool waits for them).
            for future in futures:
                future.cancel()
            raise
    return results
