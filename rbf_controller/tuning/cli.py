"""`tune`: multi-objective tuning of each RBF kernel, on Optuna, with a robustness check.

    tune --trials 200 --out results/tune                       # SQLite store results/tune/tune.db
    tune --trials 200 --out results/tune                       # again: 200 more in the same store
    tune --trials 100 --out /tmp/w1 --storage postgresql://user@host:5432/db   # one of several workers
    tune --trials 4 --out /tmp/t --kernels imq --batch 4 --duration 5 --robustness-draws 0

One Optuna study per kernel, named `<study-name>-<kernel>`, with the four objectives of
`tuning.evaluate.OBJECTIVES` (tracking RMS_e [deg], overshoot [%], settling [s], effort relative
to the baseline [-]), all minimised; the decision variables and their ranges are those of the
search space (`--space`, config/tune.yaml). Each trial's parameters are stored with the space's
distributions, so the dashboard and the importances see the real ranges.

**Sampler: NSGA-II** (`optuna.samplers.NSGAIISampler`, population = `--batch`, seeded). The
candidates are evaluated a batch at a time as lanes of the vectorised controller bank (ask B
trials, one `evaluate` call, tell B), and NSGA-II is a population method: a generation *is* a
batch, so every batch is sampled from one parent population with no loss of information, while
TPE would have to propose B points from one unchanged posterior (or lie to itself about the
pending ones). NSGA-II's cost per candidate does not grow with the history (multi-objective TPE
computes hypervolume contributions in 4-D over all trials), it needs no derivative or model of
the objectives (a settling time is discontinuous in the gains), and it shares its population
through the storage, so several workers on one PostgreSQL URL advance one generation together.
With a single worker and the same `--seed` a run is reproducible (the sampler's seed is combined
with the number of trials already stored, so a resumed run does not repeat the first one's
draws); with `--storage` each worker also mixes in its host and process id, so two workers do not
propose the same candidates.

**Storage and resumption.** Default: `sqlite:///<out>/tune.db`; `--storage URL` any SQLAlchemy
URL Optuna's RDBStorage takes (PostgreSQL for several machines). Every trial in flight has a
heartbeat (`--heartbeat` seconds); a trial whose heartbeat is older than three beats belonged to
a killed worker: the next batch of any worker (or the end of its run) marks it FAIL and queues
its parameters again (`RetryHeartbeatStaleTrialCallback`; `fail_dead_trials` also catches one
killed before its first beat), so a kill loses at most the batch in flight and never counts it as
complete. Every beat of a running worker looks for such trials too, so a long batch does not
delay the cleanup. A worker on the same machine (and PID namespace) whose process is gone, e.g.
killed by the OOM killer, has its trials failed and queued again at once, by the next run or the
next beat of a running one, without waiting for its heartbeat to age. Ctrl-C (SIGINT) and SIGTERM mark the batch in flight FAIL at
once. A second run of the same command adds `--trials` more trials to the same studies.

**Outputs** (under `--out`, from every complete trial in the store, not only this run's):
fronts.csv (each kernel's Pareto front), best_<kernel>.yaml (the best front point for
`--weights`, a ROS parameter file for `controller --params-file`), robustness.csv (with
`--robustness-draws` > 0), figures/*.png (drawn by `report.tuning_figures`) and report.md (see
`tuning.report`).

Refusals, all before the first trial (one line on stderr, nothing written or overwritten): a bad
search space or option, a numeric option outside its range (ARGUMENT_RANGES), a configuration
file over 4 MiB, an --out folder that cannot be made, a run that needs more memory than is
available (`memory_estimate`), a store that cannot be written (`check_writable`) (exit 2); an
unreachable storage (exit 1), a study name that exists
with other objectives or directions (exit 1).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from rbf_controller.tuning.space import WEIGHT_NAMES, SearchSpace, Weights

TUNED_KERNELS = tuple(k for k in KERNEL_NAMES if k != "none")  # "none" has no estimator to tune
DATABASE = "tune.db"
DEFAULT_STUDY_NAME = "rbf-tune"
WORKER = f"{socket.gethostname()}:{os.getpid()}"


def _process_space() -> str:
    """The machine boot and the PID namespace this process runs in: two workers that share it
    see each other's process ids, so one can tell at once that the other has died."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return f"{boot}/{os.readlink('/proc/self/ns/pid')}"
    except OSError:
        return ""  # no /proc: dead workers are found by their heartbeats only


PROCESS_SPACE = _process_space()
STALE_BEATS = 3  # a trial whose heartbeat is older than this many beats belongs to a dead worker


class Refused(Exception):
    """A refusal: one line for the user, and the exit code."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


class Interrupted(Exception):
    """SIGINT or SIGTERM while trials were in flight."""


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def parse_weights(text: str | None, defaults: Weights) -> Weights:
    """`tracking=1,overshoot=0.5` over `defaults` (the space's weights); refuses unknown names and
    negative or non-finite values, and all-zero weights."""
    weights = {name: float(getattr(defaults, name)) for name in WEIGHT_NAMES}
    for item in _names(text or ""):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in WEIGHT_NAMES:
            raise Refused(f"--weights: {item!r} is not name=value with name one of {', '.join(WEIGHT_NAMES)}", 2)
        try:
            number = float(value)
        except ValueError:
            raise Refused(f"--weights: {name} = {value!r} is not a number", 2) from None
        if not np.isfinite(number) or number < 0:
            raise Refused(f"--weights: {name} = {value} must be a finite number >= 0", 2)
        weights[name] = number
    if not any(weights.values()):
        raise Refused("--weights: at least one weight must be > 0", 2)
    return Weights(**weights)


# The range of every numeric option, checked before any work starts (`check_ranges`) and shown in
# --help: (low, high), both allowed. Counts are bounded where a larger one only ever meant a typo
# (a million trials per kernel is months of CPU); the robustness draws as the search space's own
# robustness.draws; --duration by a day, the memory a run needs is bounded apart (memory_estimate).
ARGUMENT_RANGES = {
    "trials": (1, 1_000_000),
    "batch": (1, 4096),
    "workers": (1, 64),
    "seed": (0, 2**63 - 1),
    "heartbeat": (1, 3600),  # [s]
    "duration": (1.0, 86_400.0),  # [s]
    "robustness_draws": (0, 100_000),
}


def _range_text(name: str) -> str:
    low, high = ARGUMENT_RANGES[name]
    return f"[{low:g}, {high:g}]" if isinstance(low, float) else f"[{low}, {high}]"


class _ArgumentParser(argparse.ArgumentParser):
    """argparse's errors in one line (argparse prints the whole usage, six lines, first)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def parse_arguments(argv: list[str] | None) -> argparse.Namespace:
    parser = _ArgumentParser(prog="tune", description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, required=True, help=f"trials to add per kernel in this run ({_range_text('trials')})")
    parser.add_argument("--out", type=Path, required=True, help="output folder (and the default SQLite store)")
    parser.add_argument("--kernels", type=_names, default=list(TUNED_KERNELS),
                        help="comma-separated kernels to tune (default: gaussian,laplacian,imq)")
    parser.add_argument("--batch", type=int, default=32,
                        help="candidates evaluated together as lanes of the controller bank; NSGA-II's "
                             f"population size ({_range_text('batch')}; default: 32)")
    parser.add_argument("--storage", default=None,
                        help="Optuna storage URL, e.g. postgresql://user@host:5432/db (default: sqlite:///OUT/tune.db)")
    parser.add_argument("--study-name", default=DEFAULT_STUDY_NAME,
                        help=f"prefix of the studies' names, <name>-<kernel> (default: {DEFAULT_STUDY_NAME})")
    parser.add_argument("--space", type=Path, default=None, help="search space file (default: config/tune.yaml)")
    parser.add_argument("--study", type=Path, default=None, help="study file (default: config/study.yaml)")
    parser.add_argument("--duration", type=float, default=None, help=f"trial length [s] ({_range_text('duration')} s, and past the square's first step; "
                             "default: the study's, 62 s)")
    parser.add_argument("--robustness-draws", type=int, default=None,
                        help=f"plants the best point per kernel is re-evaluated on ({_range_text('robustness_draws')}; "
                             "default: the space's; 0: none)")
    parser.add_argument("--weights", default=None,
                        help="weighting for the best point, e.g. tracking=1,overshoot=1,settling=1,effort=1 "
                             "(default: the space's)")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes each batch's lanes are split over (2: one per core of a 2-core machine; "
                             f"{_range_text('workers')}; default: 1)")
    parser.add_argument("--seed", type=int, default=0, help=f"sampler seed ({_range_text('seed')}; default: 0)")
    parser.add_argument("--heartbeat", type=int, default=10,
                        help=f"seconds between heartbeats of trials in flight; a trial silent for {STALE_BEATS} "
                             "beats belonged to a killed worker and is failed and retried "
                             f"({_range_text('heartbeat')} s; default: 10)")
    parser.add_argument("--quiet", action="store_true", help="no progress or file list on stderr")
    return parser.parse_args(argv)


# --------------------------------------------------------------------------------------------
# Storage and studies


def storage_url(args: argparse.Namespace) -> str:
    """The store's SQLAlchemy URL. A PostgreSQL URL without a driver gets psycopg2's (the one
    the package installs, `psycopg2-binary`): SQLAlchemy 2.1 would otherwise pick psycopg 3."""
    if args.storage is None:
        return f"sqlite:///{(args.out / DATABASE).resolve()}"
    scheme, sep, rest = args.storage.partition("://")
    if sep and scheme in ("postgresql", "postgres"):
        return f"postgresql+psycopg2://{rest}"
    return args.storage


def _redacted(url: str) -> str:
    """The URL without its password, for messages."""
    scheme, sep, rest = url.partition("://")
    if sep and "@" in rest.split("/", 1)[0]:
        credentials, host = rest.split("@", 1)
        user = credentials.split(":", 1)[0]
        return f"{scheme}://{user}{':***' if ':' in credentials else ''}@{host}"
    return url


def _first_line(error: BaseException) -> str:
    text = str(getattr(error, "orig", None) or error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def open_storage(url: str, heartbeat: int, shown: str | None = None):
    """Optuna's RDBStorage at `url`, with heartbeats, stale trials retried once; Refused if the
    URL does not name a database that answers (named in the refusal as `shown`, the user's URL)."""
    from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback

    engine_kwargs = {}
    if url.startswith("postgresql"):
        engine_kwargs = {"connect_args": {"connect_timeout": 10}}  # a dead host: a refusal in 10 s, not a hang
    from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

    for attempt in range(5):
        try:
            with _optuna_quiet():
                return RDBStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=heartbeat,
                                  grace_period=STALE_BEATS * heartbeat,
                                  heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=1))
        except (IntegrityError, ProgrammingError, OperationalError) as error:
            # Workers started together on an empty database race to create Optuna's tables; the
            # loser's CREATE fails on a duplicate (SQLite: an OperationalError "table ... already
            # exists"). The tables exist then: open it again. Any other OperationalError is a refusal.
            if isinstance(error, OperationalError) and "already exists" not in str(error):
                raise Refused(f"cannot open storage {_redacted(shown or url)}: {_first_line(error)}") from None
            if attempt == 4:
                raise Refused(f"cannot open storage {_redacted(shown or url)}: {_first_line(error)}") from None
            time.sleep(0.5 * (attempt + 1))
        except Exception as error:  # sqlalchemy's OperationalError, ArgumentError, a missing driver, ...
            raise Refused(f"cannot open storage {_redacted(shown or url)}: {_first_line(error)}") from None


def check_writable(storage, shown: str) -> None:
    """Refused (exit 2) if the store cannot be written (a read-only SQLite file or URL, a
    PostgreSQL role or database that is read-only): Optuna would fail only at the first write,
    with a StorageInternalError and its traceback. The probe rewrites the schema row with itself
    in a transaction that is rolled back, so nothing changes."""
    from sqlalchemy import text

    try:
        with storage.engine.connect() as connection:
            transaction = connection.begin()
            try:
                connection.execute(text("UPDATE version_info SET schema_version = schema_version"))
            finally:
                transaction.rollback()
    except Exception as error:  # sqlalchemy's OperationalError ("attempt to write a readonly database"), ...
        raise Refused(f"cannot write to storage {_redacted(shown)}: {_first_line(error)}", 2) from None


class _optuna_quiet:
    """Optuna's INFO lines ("A new study created ...") off while the block runs."""

    def __enter__(self):
        import optuna

        self._level = optuna.logging.get_verbosity()
        optuna.logging.set_verbosity(optuna.logging.WARNING)

    def __exit__(self, *exc):
        import optuna

        optuna.logging.set_verbosity(self._level)


def study_names(prefix: str, kernels) -> dict[str, str]:
    return {kernel: f"{prefix}-{kernel}" for kernel in kernels}


def check_existing(storage, names: dict[str, str], objectives) -> None:
    """Refuses (before anything is created) a study of one of `names` that already exists with
    other directions or objective names than the four minimised `objectives`."""
    import optuna

    existing = set(optuna.study.get_all_study_names(storage))
    for name in names.values():
        if name not in existing:
            continue
        study = optuna.load_study(study_name=name, storage=storage)
        directions = [d.name.lower() for d in study.directions]
        metric_names = study.metric_names
        if directions != ["minimize"] * len(objectives) or (metric_names is not None and list(metric_names) != list(objectives)):
            # a study made without metric names (Optuna's default) has only its directions to show
            theirs = (", ".join(f"{n} ({d})" for n, d in zip(metric_names, directions)) if metric_names else
                      f"{len(directions)} unnamed: {', '.join(directions)}")
            raise Refused(f"study {name!r} exists in the storage with other objectives ({theirs}); tune's are "
                          f"{', '.join(objectives)}, all minimised: choose another --study-name")


def _sampler_seed(seed: int, name: str, stored_trials: int, shared: bool) -> int:
    parts = [str(seed), name, str(stored_trials)]
    if shared:  # several workers may start at once on one store: each its own stream
        parts += [socket.gethostname(), str(os.getpid()), str(time.time_ns())]
    return int.from_bytes(hashlib.sha256("/".join(parts).encode()).digest()[:4], "little")


def open_studies(storage, names: dict[str, str], objectives, batch: int, seed: int, shared: bool) -> dict:
    import optuna

    studies = {}
    with _optuna_quiet():
        for kernel, name in names.items():
            study = optuna.create_study(study_name=name, storage=storage, directions=["minimize"] * len(objectives),
                                        load_if_exists=True)
            if study.metric_names is None:
                study.set_metric_names(list(objectives))
            stored = len(study.get_trials(deepcopy=False))
            study.sampler = optuna.samplers.NSGAIISampler(population_size=max(2, batch),
                                                          seed=_sampler_seed(seed, name, stored, shared))
            studies[kernel] = study
    return studies


def distributions(space) -> dict:
    """The Optuna distribution of each decision variable of the space (`SearchSpace.variables`)."""
    from optuna.distributions import FloatDistribution, IntDistribution

    return {v.name: IntDistribution(int(v.low), int(v.high), log=v.log) if v.integer else
            FloatDistribution(float(v.low), float(v.high), log=v.log) for v in space.variables}


# --------------------------------------------------------------------------------------------
# The ask/tell loop


class Heartbeat:
    """Records a heartbeat for every trial in flight, every `interval` seconds, in a thread, and
    at each beat reaps the trials of dead workers in `studies` (`fail_dead_trials`), so that a
    worker killed while this one evaluates a long batch (the OOM killer's SIGKILL leaves no
    chance to clean up) does not leave its trials RUNNING until this run's next batch."""

    def __init__(self, storage, interval: float, studies: dict | None = None) -> None:
        self.storage, self.interval = storage, interval
        self.studies = dict(studies or {})
        self.trial_ids: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tune-heartbeat", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def add(self, trial_id: int) -> None:
        self.storage.record_heartbeat(trial_id)  # at once: a trial without a beat is never found stale
        with self._lock:
            self.trial_ids.add(trial_id)

    def remove(self, trial_id: int) -> None:
        with self._lock:
            self.trial_ids.discard(trial_id)

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            with self._lock:
                ids = list(self.trial_ids)
            for trial_id in ids:
                try:
                    self.storage.record_heartbeat(trial_id)
                except Exception:  # a storage hiccup: the next beat retries; a dead store ends the run anyway
                    pass
            for study in self.studies.values():
                if self._stop.is_set():
                    break
                try:
                    fail_dead_trials(study, STALE_BEATS * self.interval)
                except Exception:  # as for a beat: the next one retries
                    pass


@dataclass
class RunCounts:
    complete: int = 0
    failed: int = 0
    seconds: float = 0.0


def fail_dead_trials(study, grace_seconds: float) -> None:
    """FAIL (and queue again) the trials of workers that died.

    A trial with a heartbeat: Optuna's `fail_stale_trials` (no beat for `grace_seconds`). A
    worker killed between creating a trial and its first beat leaves one that Optuna never finds
    stale; every live worker names itself on its trial (user attribute "worker") right after
    that first beat, so a RUNNING trial without a name, started more than `grace_seconds` ago
    (by this machine's clock), is such an orphan. A trial of a worker on this machine and in this
    PID namespace (user attribute "process_space", `PROCESS_SPACE`) whose process no longer exists
    is failed at once, without waiting for its heartbeat to age: a run started right after an
    OOM kill cleans up after it. (A process id taken again by another process only delays that
    to the heartbeat's rule.)"""
    import datetime

    import optuna
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    optuna.storages.fail_stale_trials(study)
    now = datetime.datetime.now()
    callback = study._storage.get_heartbeat_stale_trial_callback()
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if "worker" in trial.user_attrs:
            if not _died_here(trial.user_attrs):
                continue
        elif trial.datetime_start is None or (now - trial.datetime_start).total_seconds() <= grace_seconds:
            continue
        try:
            if study._storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL) and callback:
                callback(study, study._storage.get_trial(trial._trial_id))
        except UpdateFinishedTrialError:  # another worker failed it first
            pass


def _died_here(attributes) -> bool:
    """True if the worker named in a trial's user `attributes` ran in this PROCESS_SPACE and its
    process is gone."""
    if not PROCESS_SPACE or attributes.get("process_space") != PROCESS_SPACE:
        return False
    try:
        pid = int(str(attributes["worker"]).rsplit(":", 1)[1])
    except (IndexError, ValueError):
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # alive, another user's
        return False
    try:  # a zombie (killed, not yet waited for by its parent) is dead too
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def run_batches(studies: dict, storage, trials: int, batch: int, evaluate_batch, heartbeat: Heartbeat,
                log=None) -> dict[str, RunCounts]:
    """Ask/evaluate/tell `trials` trials per kernel, `batch` at a time, the kernels in turn.

    `evaluate_batch(kernel, trials) -> (len(trials), 4)` gives the objectives on the nominal
    plant. A candidate with a non-finite objective is told FAIL (Optuna refuses NaN values)."""
    import optuna
    from optuna.trial import TrialState

    counts = {kernel: RunCounts() for kernel in studies}
    remaining = dict.fromkeys(studies, trials)
    while any(remaining.values()):
        for kernel, study in studies.items():
            if not remaining[kernel]:
                continue
            fail_dead_trials(study, STALE_BEATS * heartbeat.interval)  # a killed worker's: FAIL, queued again
            size = min(batch, remaining[kernel])
            started = time.perf_counter()
            in_flight, told = [], set()
            try:
                for _ in range(size):
                    GATE.check()
                    trial = study.ask(fixed_distributions=evaluate_batch.distributions)
                    in_flight.append(trial)
                    heartbeat.add(trial._trial_id)
                    # which machine and process evaluated it; after the first beat (fail_dead_trials)
                    trial.set_user_attr("process_space", PROCESS_SPACE)  # first: with "worker" it is judged
                    trial.set_user_attr("worker", WORKER)
                with GATE.evaluation():
                    values = evaluate_batch(kernel, [trial.params for trial in in_flight])
                for trial, objectives in zip(in_flight, values):
                    if np.all(np.isfinite(objectives)):
                        study.tell(trial, [float(v) for v in objectives])
                        counts[kernel].complete += 1
                    else:
                        trial.set_user_attr("fail_reason", f"non-finite objectives {list(map(float, objectives))}")
                        study.tell(trial, state=TrialState.FAIL)
                        counts[kernel].failed += 1
                    told.add(trial._trial_id)
                    heartbeat.remove(trial._trial_id)
            except BaseException:
                # Interrupted (or the evaluation failed): what was asked and not told ends FAIL now.
                for trial in in_flight:
                    if trial._trial_id not in told:
                        try:
                            study.tell(trial, state=TrialState.FAIL)
                        except Exception:
                            pass
                        heartbeat.remove(trial._trial_id)
                raise
            remaining[kernel] -= size
            counts[kernel].seconds += time.perf_counter() - started
            if log:
                log(f"  {kernel:9s} {trials - remaining[kernel]:5d}/{trials} trials "
                    f"({size} in {time.perf_counter() - started:5.1f} s)")
    for study in studies.values():
        fail_dead_trials(study, STALE_BEATS * heartbeat.interval)
    return counts


class InterruptGate:
    """SIGINT/SIGTERM handling that never splits a storage update: the signal raises Interrupted
    at once only while an evaluation runs (`open`); at any other time (asking a trial, telling
    it) it is remembered and raised at the next `check`, so a trial is never created in the
    store without being known to the run that must fail it."""

    def __init__(self) -> None:
        self.pending: str | None = None
        self.is_open = False

    def handler(self, signum, frame) -> None:
        self.pending = signal.Signals(signum).name
        if self.is_open:
            self.is_open = False
            raise Interrupted(self.pending)

    def check(self) -> None:
        if self.pending:
            raise Interrupted(self.pending)

    def evaluation(self):
        gate = self

        class _Open:
            def __enter__(self):
                gate.check()
                gate.is_open = True

            def __exit__(self, *exc):
                gate.is_open = False

        return _Open()


GATE = InterruptGate()


# --------------------------------------------------------------------------------------------
# The command


def check_ranges(args: argparse.Namespace) -> None:
    """Refused (exit 2) for a numeric option outside ARGUMENT_RANGES (NaN is outside every range)."""
    for name, (low, high) in ARGUMENT_RANGES.items():
        value = getattr(args, name)
        if value is not None and not low <= value <= high:
            unit = " s" if name in ("duration", "heartbeat") else ""
            shown = f"{value:g}" if isinstance(value, float) else str(value)
            raise Refused(f"--{name.replace('_', '-')} {shown}: must be in {_range_text(name)}{unit}", 2)


def load_inputs(args: argparse.Namespace):
    """The search space, the study, the kernels and the weights, or Refused (exit 2)."""
    from rbf_controller.study.config import StudyConfig

    check_ranges(args)
    unknown = [k for k in args.kernels if k not in TUNED_KERNELS]
    if unknown or not args.kernels:
        raise Refused(f"--kernels: {', '.join(unknown) or 'none given'}; allowed: {', '.join(TUNED_KERNELS)} "
                      "('none' has no estimator to tune)", 2)
    try:
        space = SearchSpace.from_file(args.space or config_file("tune.yaml"))
        study = StudyConfig.from_file(args.study or config_file("study.yaml"))
        if args.duration is not None:
            study = study.subset(duration=args.duration)
    except (ConfigError, FileNotFoundError) as error:
        raise Refused(str(error), 2) from None
    first_steps = [r.start_delay for r in study.references.values() if r.shape == "square"]
    if first_steps and study.duration <= max(first_steps):  # no step to score: no overshoot, no settling
        raise Refused(f"--duration {study.duration:g}: the square reference's first step comes at "
                      f"{max(first_steps):g} s; give a longer one", 2)
    weights = parse_weights(args.weights, space.weights)
    return space, study, list(dict.fromkeys(args.kernels)), weights


# [bytes] per lane and control period of the traces one evaluation holds until it scores them
# (study.closed_loop.simulate keeps the 12 state fields and the reference's samples, float64):
# measured 120-136 B as the growth of peak RSS over 15-99 lanes and 5,000-20,000 samples, + 6 %.
TRACE_BYTES_PER_LANE_SAMPLE = 144
RUNTIME_BYTES = 320 * 2**20  # [bytes] the interpreter with numpy, numba, optuna, matplotlib (measured 270 MiB)


def memory_estimate(samples: int, references: int, batch: int, workers: int, robustness_draws: int) -> int:
    """[bytes] the peak memory of a run, before it starts:

        RUNTIME_BYTES + TRACE_BYTES_PER_LANE_SAMPLE · samples · max(nominal lanes, robustness lanes)

    samples            duration [s] · rate [Hz], the control periods of a trial
    nominal lanes      references · (batch + min(workers, batch)): a batch's candidates on every
                       reference, plus a baseline lane per reference for each worker's group
    robustness lanes   references · 2 · min(robustness_draws, evaluate.PLANTS_PER_BANK): one best
                       point and its baseline on every reference and plant draw (one kernel, one
                       tuning and at most PLANTS_PER_BANK draws at a time)

    Every evaluation holds its lanes' whole traces until it scores them, so memory grows with the
    duration: 7 GB per 1,000 s of trial for the default batch of 32 (99 lanes; the robustness
    draws' 96 lanes about the same). Measured peak RSS of whole runs (kernel imq) against this
    estimate: 10 s, batch 8, no draws 281 MiB (estimate 339); 62 s, batch 32, no draws 664 MiB
    (741); 200 s, batch 16, no draws 928 MiB (1,020); 62 s, batch 8, 32 draws 660 MiB (729);
    20 s, batch 8, 200 draws 392 MiB (452)."""
    nominal_lanes = references * (batch + min(workers, batch))
    from rbf_controller.tuning.evaluate import PLANTS_PER_BANK

    robustness_lanes = references * 2 * min(robustness_draws, PLANTS_PER_BANK)
    return RUNTIME_BYTES + TRACE_BYTES_PER_LANE_SAMPLE * samples * max(nominal_lanes, robustness_lanes)


def available_memory_bytes() -> int | None:
    """[bytes] the memory this process may still take: the least of the kernel's MemAvailable, the
    room left under its cgroup's memory.max (a container's limit) and under its RLIMIT_AS (the
    address space, e.g. `ulimit -v`); None where none of them can be read."""
    import resource

    room = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                room.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    try:
        cgroup = Path("/proc/self/cgroup").read_text().strip().split("::", 1)[1]
        folder = Path("/sys/fs/cgroup") / cgroup.lstrip("/")
        limit = (folder / "memory.max").read_text().strip()
        if limit != "max":
            room.append(int(limit) - int((folder / "memory.current").read_text()))
    except (OSError, ValueError, IndexError):
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        try:
            status = Path("/proc/self/status").read_text()
            used = next(int(line.split()[1]) * 1024 for line in status.splitlines() if line.startswith("VmSize:"))
            room.append(soft - used)
        except (OSError, ValueError, StopIteration):
            room.append(soft)
    return max(0, min(room)) if room else None


def check_memory(args: argparse.Namespace, study_config, robustness_draws: int) -> None:
    """Refused (exit 2) if `memory_estimate` of this run exceeds `available_memory_bytes`."""
    samples = int(round(study_config.duration * study_config.controller.rate_hz))
    batch = min(args.batch, args.trials)  # a run of fewer trials never fills a batch
    needed = memory_estimate(samples, len(study_config.references), batch, args.workers, robustness_draws)
    available = available_memory_bytes()
    if available is not None and needed > available:
        raise Refused(f"this run needs about {needed / 2**30:.1f} GiB ({study_config.duration:g} s trials at "
                      f"{study_config.controller.rate_hz:g} Hz, batch {batch}, {robustness_draws} robustness "
                      f"draws) but {available / 2**30:.1f} GiB are available: shorten --duration or lower --batch "
                      f"or --robustness-draws", 2)


def make_out(out: Path) -> list[Path]:
    """Makes the folder `out` (and its missing parents); returns the folders it created,
    outermost first. Refused (exit 2) if `out` is not a folder or cannot be made one."""
    if out.exists() and not out.is_dir():
        raise Refused(f"--out {out} exists and is not a folder", 2)
    missing = [folder for folder in (out, *out.parents) if not folder.exists()][::-1]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        for folder in reversed(missing):  # those this call made before it failed
            try:
                folder.rmdir()
            except OSError:
                pass
        raise Refused(f"--out {out}: cannot create the folder: {error.strerror}", 2) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise Refused(f"--out {out}: the folder is not writable", 2)
    return missing


def _quiet_optuna_warnings() -> None:
    """Optuna's notes that heartbeats, metric names and stale-trial checks are experimental, and
    that heartbeats are meant for Study.optimize (here the CLI records them itself, see
    Heartbeat), say nothing a user of `tune` can act on."""
    import warnings

    from optuna.exceptions import ExperimentalWarning

    warnings.filterwarnings("ignore", category=ExperimentalWarning)
    warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used with Study.optimize")
    warnings.filterwarnings("ignore", message="PedAnovaImportanceEvaluator computes the importances of params to "
                                              "achieve low")  # low is what tune wants: every target is minimised


def main(argv: list[str] | None = None) -> int:
    args = parse_arguments(argv)
    _quiet_optuna_warnings()
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    try:
        return _run(args, say)
    except Refused as refusal:
        print(f"tune: {refusal}", file=sys.stderr)
        return refusal.code


def _run(args: argparse.Namespace, say) -> int:
    from rbf_controller.tuning import evaluate as evaluation
    from rbf_controller.tuning.report import write_outputs

    space, study_config, kernels, weights = load_inputs(args)
    robustness_draws = space.robustness.draws if args.robustness_draws is None else args.robustness_draws
    check_memory(args, study_config, robustness_draws)
    objectives = tuple(evaluation.OBJECTIVES)
    # The output folder first (the default store lives in it, and a folder that cannot be made is
    # better refused now than after the trials); removed again if the storage is refused.
    created = make_out(args.out)
    url = storage_url(args)
    names = study_names(args.study_name, kernels)
    try:
        storage = open_storage(url, args.heartbeat, shown=args.storage)
        check_writable(storage, args.storage or url)
        check_existing(storage, names, objectives)
    except Refused:
        for folder in reversed(created):
            try:
                folder.rmdir()
            except OSError:  # not empty (a store file SQLite created): left
                break
        raise
    studies = open_studies(storage, names, objectives, args.batch, args.seed, shared=args.storage is not None)

    def evaluate_batch(kernel, candidates):
        # (n_candidates, 4): the nominal plant, the only one
        return evaluation.evaluate(study_config, kernel, candidates, None, space, workers=args.workers)[:, 0]

    evaluate_batch.distributions = distributions(space)
    say(f"tune: {args.trials} trial(s) per kernel ({', '.join(kernels)}), batches of {args.batch}, "
        f"{study_config.duration:g} s per reference; storage {_redacted(url)}")
    GATE.pending = None
    previous = {signum: signal.signal(signum, GATE.handler) for signum in (signal.SIGINT, signal.SIGTERM)}
    started = time.perf_counter()
    try:
        with Heartbeat(storage, args.heartbeat, studies) as heartbeat:
            counts = run_batches(studies, storage, args.trials, args.batch, evaluate_batch, heartbeat, log=say)
    except Interrupted as interruption:
        print(f"tune: interrupted ({interruption}); the trials in flight are marked FAIL, every told one is "
              f"stored in {_redacted(url)}: run the same command again to continue", file=sys.stderr)
        return 130
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    elapsed = time.perf_counter() - started
    evaluated = sum(c.complete + c.failed for c in counts.values())
    rate = 60.0 * evaluated / elapsed if elapsed > 0 else float("nan")
    say(f"tune: {evaluated} trials in {elapsed:.1f} s ({rate:.0f} trials/min, {len(study_config.references)} "
        f"references of {study_config.duration:g} s each)")
    paths = write_outputs(
        args.out, studies=studies, study_config=study_config, space=space, weights=weights, objectives=objectives,
        robustness_draws=robustness_draws, storage_url=url if args.storage is None else _redacted(url),
        run={"trials": args.trials, "batch": args.batch, "seconds": elapsed, "trials_per_minute": rate,
             "counts": counts, "seed": args.seed})
    for path in paths:
        say(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
