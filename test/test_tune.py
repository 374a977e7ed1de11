"""`tune`: the Optuna studies, their store, resumption, workers on PostgreSQL, and what it writes.

The evaluation is the cheap deterministic fake of `tune_fake` (objectives from the candidate's
values; the real search space and robustness draws), so these tests are about the command, not
the controller's numbers; one end-to-end run checks the stored numbers against the real
evaluation. Its ROS domain: this file's row of ros_helpers.DOMAINS.
"""

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import optuna
import pytest
import sqlalchemy.exc
from optuna.trial import TrialState

import tune_fake
from conftest import CONFIG
from helpers import billion_laughs
from rbf_controller.core.config import ControllerConfig
from rbf_controller.study.config import StudyConfig
from rbf_controller.tuning.evaluate import evaluate
from rbf_controller.tuning.space import SearchSpace

from ros_helpers import domains_of, ros_env

HERE = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent
KERNELS = ("gaussian", "laplacian", "imq")
OBJECTIVES = ("tracking_deg", "overshoot_pct", "settling_s", "effort_ratio")
PG_BIN = Path("/usr/lib/postgresql/15/bin")


@pytest.fixture
def tune(monkeypatch):
    """`tune` in this process with the fake evaluation: tune(*argv) -> exit code."""
    tune_fake.install(monkeypatch)
    from rbf_controller.tuning.cli import main

    return lambda *argv: main([str(a) for a in argv])


def _worker(*argv, delay=0.0, **popen):
    """`tune` with the fake evaluation in a subprocess (to be killed, or one of several workers)."""
    env = {**os.environ, "TUNE_FAKE_DELAY": str(delay), "PYTHONPATH": str(HERE)}
    return subprocess.Popen([sys.executable, str(HERE / "tune_fake.py"), *map(str, argv)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def _states(url, name):
    study = optuna.load_study(study_name=name, storage=url)
    return [t.state for t in study.get_trials(deepcopy=False)]


def _sqlite(out):
    return f"sqlite:///{out / 'tune.db'}"


def test_four_trials_write_the_store_fronts_best_params_figures_and_report_and_a_second_run_adds_four(tune, tmp_path):
    out = tmp_path / "tune"
    arguments = ("--trials", 4, "--out", out, "--batch", 2, "--robustness-draws", 4, "--quiet",
                 "--weights", "tracking=2,effort=0.5")
    assert tune(*arguments) == 0
    for name in ("tune.db", "fronts.csv", "report.md", "robustness.csv", "figures/pareto_fronts.png",
                 "figures/importances.png", "figures/robustness.png", *(f"best_{k}.yaml" for k in KERNELS)):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for kernel in KERNELS:
        assert _states(_sqlite(out), f"rbf-tune-{kernel}") == [TrialState.COMPLETE] * 4

    assert tune(*arguments) == 0  # the same command again: 4 more in the same store
    for kernel in KERNELS:
        study = optuna.load_study(study_name=f"rbf-tune-{kernel}", storage=_sqlite(out))
        trials = study.get_trials(states=(TrialState.COMPLETE,))
        assert len(trials) == 8 and sorted(t.number for t in trials) == list(range(8))
        assert [d.name for d in study.directions] == ["MINIMIZE"] * 4 and study.metric_names == list(OBJECTIVES)
        # each trial's parameters are stored with the space's distributions
        assert set(trials[0].distributions) >= {"eta", "gamma", "neurons", "mu", "s_scale"}
        assert isinstance(trials[0].distributions["neurons"], optuna.distributions.IntDistribution)

    # fronts.csv: the Pareto front of ALL complete trials (both runs), one best row per kernel
    rows = list(csv.DictReader((out / "fronts.csv").open()))
    for kernel in KERNELS:
        study = optuna.load_study(study_name=f"rbf-tune-{kernel}", storage=_sqlite(out))
        front = {t.number for t in study.best_trials}
        mine = [r for r in rows if r["kernel"] == kernel]
        assert {int(r["trial"]) for r in mine} == front
        (best,) = [r for r in mine if r["best"] == "1"]
        assert float(best["score"]) == min(float(r["score"]) for r in mine)
        # the best params file is a controller parameter file with that trial's values
        config = ControllerConfig.from_params_file(out / f"best_{kernel}.yaml")
        assert config.kernel == kernel
        assert config.eta[0] == pytest.approx(float(best["eta"]))
        assert config.gamma[0] == pytest.approx(float(best["gamma"]))
        assert config.neurons[0] == int(best["neurons"])
        assert config.mu[0] == pytest.approx(float(best["mu"]))
        assert config.s_scale[0] == pytest.approx(float(best["s_scale"]))
    report = (out / "report.md").read_text()
    assert f"optuna-dashboard sqlite:///{(out / 'tune.db').resolve()}" in report
    assert "trials per minute" in report and "figures/pareto_fronts.png" in report
    assert "| gaussian | 8 | 0 | 0 |" in report  # complete, failed, in flight: from the whole store
    assert "tracking = 2" in report and "effort = 0.5" in report  # --weights over the space's
    # 8 complete trials per kernel: the tuned kernels are not ranked, and the report says why
    assert "**Too few trials to rank the tuned kernels**: gaussian 8, laplacian 8, imq 8 complete trial(s)" in report
    assert "Ranking of the tuned best points" not in report and "not judged: too few trials" in report
    header = "| kernel | complete trials | best score | 95 % interval |"
    lines = report.splitlines()
    tuned_table = lines[lines.index(header) + 2:lines.index(header) + 2 + len(KERNELS)]
    for kernel, row in zip(KERNELS, tuned_table):
        assert row.startswith(f"| {kernel} | 8 | ")
        best = float(row.split("|")[3])
        low = float(row.split("|")[4].strip(" []").split(",")[0])
        (in_csv,) = [r for r in rows if r["kernel"] == kernel and r["best"] == "1"]
        assert best == low == pytest.approx(float(in_csv["score"]), rel=1e-3)  # 4 significant digits
    # the Pareto figure's caption says what its zoom left out
    assert "lie beyond the drawn range" in report or "trials lie inside the drawn range" in report


def test_a_run_with_the_real_evaluation_stores_what_evaluate_gives_and_writes_every_output(tmp_path):
    from rbf_controller.tuning.cli import main

    out = tmp_path / "tune"
    kernels = ("gaussian", "imq")
    assert main(["--trials", "4", "--batch", "4", "--kernels", ",".join(kernels), "--duration", "2",
                 "--robustness-draws", "2", "--out", str(out), "--quiet"]) == 0
    for name in ("tune.db", "fronts.csv", "robustness.csv", "report.md", "figures/pareto_fronts.png",
                 "figures/importances.png", "figures/robustness.png", *(f"best_{k}.yaml" for k in kernels)):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader((out / "fronts.csv").open()))
    space = SearchSpace.from_file(CONFIG / "tune.yaml")
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(duration=2.0)
    trials = {k: optuna.load_study(study_name=f"rbf-tune-{k}", storage=_sqlite(out)).get_trials(
        states=(TrialState.COMPLETE,)) for k in kernels}
    for kernel in kernels:
        assert [t.number for t in trials[kernel]] == [0, 1, 2, 3]
        (best,) = [r for r in rows if r["kernel"] == kernel and r["best"] == "1"]
        params = trials[kernel][int(best["trial"])].params
        assert ControllerConfig.from_params_file(out / f"best_{kernel}.yaml") == \
            space.controller_config(study.controller, kernel, params)
    # one trial's objectives in fronts.csv are evaluate's for its parameters, called directly
    row = rows[0]
    batch = trials[row["kernel"]]  # the one batch of 4 it was evaluated in
    direct = evaluate(study, row["kernel"], [batch[int(row["trial"])].params], space=space)[0, 0]
    in_csv = [float(row[o]) for o in OBJECTIVES]
    if len({t.params["neurons"] for t in batch}) == 1:
        assert in_csv == list(direct)
    else:  # the batch padded every network to its largest: rounding (evaluate's docstring)
        assert in_csv == pytest.approx(list(direct), rel=1e-9, abs=0)


def _bad_space(tmp_path):
    """The package's search space with η's range reversed."""
    import yaml

    document = yaml.safe_load((CONFIG / "tune.yaml").read_text())
    document["space"]["eta"] = {"low": 100.0, "high": 1.0, "log": True}
    path = tmp_path / "tune.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


@pytest.mark.parametrize("arguments, code, message", [
    (("--space", "BAD_SPACE"), 2, "eta"),
    (("--kernels", "gaussian,none"), 2, "--kernels: none"),
    (("--weights", "speed=1"), 2, "--weights: 'speed=1'"),
    (("--weights", "tracking=-1"), 2, "must be a finite number >= 0"),
    (("--batch", "0"), 2, "--batch 0"),
    (("--storage", "postgresql://nobody:secret@127.0.0.1:1/nothing"), 1,
     "cannot open storage postgresql://nobody:***@127.0.0.1:1/nothing: connection to server at \"127.0.0.1\", port 1 failed"),
    (("--storage", "nosuchdb://x"), 1, "cannot open storage nosuchdb://x"),
    # every numeric option within its documented range (--help), refused before any work starts
    (("--duration", "1e6"), 2, "--duration 1e+06: must be in [1, 86400] s"),  # was OOM-killed at 24 GB
    (("--duration", "1e300"), 2, "--duration 1e+300: must be in [1, 86400] s"),  # was a ValueError traceback
    (("--duration", "1e-9"), 2, "--duration 1e-09: must be in [1, 86400] s"),  # was a ValueError traceback
    (("--duration", "nan"), 2, "--duration nan: must be in [1, 86400] s"),
    (("--duration", "1"), 2, "--duration 1: the square reference's first step comes at 1 s"),
    (("--robustness-draws", "1000000000"), 2, "--robustness-draws 1000000000: must be in [0, 100000]"),
    (("--heartbeat", str(10**20)), 2, "--heartbeat 100000000000000000000: must be in [1, 3600] s"),
    (("--trials", "2000000"), 2, "--trials 2000000: must be in [1, 1000000]"),
    (("--workers", "0"), 2, "--workers 0: must be in [1, 64]"),
    (("--seed", "-1"), 2, "--seed -1: must be in [0, 9223372036854775807]"),
    # an output folder that cannot be made: refused before the trials (had been 3 tracebacks)
    (("--out", "/dev/null/x"), 2, "--out /dev/null/x: cannot create the folder: Not a directory"),
    (("--out", "/proc/no-such-folder/x"), 2, "--out /proc/no-such-folder/x: cannot create the folder: No such file"),
    # a file without end is read up to the cap, not until the machine is out of memory
    (("--space", "/dev/zero"), 2, "tuning file /dev/zero: larger than 4 MiB"),
    (("--study", "/dev/zero"), 2, "study file /dev/zero: larger than 4 MiB"),
    # a "billion laughs" (9^9 strings from a few hundred bytes) is refused before it is built
    (("--space", "LAUGHS"), 2, "laughs.yaml: line 1, column 4: YAML anchors and aliases are refused"),
    (("--study", "LAUGHS"), 2, "laughs.yaml: line 1, column 4: YAML anchors and aliases are refused"),
])
def test_bad_input_is_refused_in_one_line_and_writes_nothing(tune, tmp_path, capsys, arguments, code, message):
    out = tmp_path / "out"
    arguments = [str(_bad_space(tmp_path)) if a == "BAD_SPACE" else str(billion_laughs(tmp_path / "laughs.yaml"))
                 if a == "LAUGHS" else a for a in arguments]
    assert tune("--trials", 2, "--out", out, *arguments) == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tune: ") and message in lines[0], lines
    assert not out.exists()


def test_a_study_name_that_exists_with_other_objectives_is_refused_and_left_as_it_was(tune, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    url = _sqlite(out)
    other = optuna.create_study(study_name="mine-imq", storage=url, directions=["maximize", "minimize"])
    with pytest.warns(optuna.exceptions.ExperimentalWarning):
        other.set_metric_names(["accuracy", "latency"])
    other.add_trial(optuna.trial.create_trial(params={"x": 1.0}, distributions={
        "x": optuna.distributions.FloatDistribution(0, 2)}, values=[0.9, 3.0]))
    (out / "report.md").write_text("an earlier report\n")
    database = (out / "tune.db").read_bytes()

    assert tune("--trials", 2, "--out", out, "--study-name", "mine", "--kernels", "gaussian,imq") == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "study 'mine-imq' exists in the storage with other objectives (accuracy (maximize), " \
        "latency (minimize)); tune's are tracking_deg, overshoot_pct, settling_s, effort_ratio" in lines[0], lines
    assert (out / "report.md").read_text() == "an earlier report\n"
    assert sorted(p.name for p in out.iterdir()) == ["report.md", "tune.db"]
    assert (out / "tune.db").read_bytes() == database  # not even mine-gaussian was created
    assert optuna.study.get_all_study_names(url) == ["mine-imq"]


def _count(url, name, state):
    if url.startswith("sqlite:///") and not Path(url.removeprefix("sqlite:///")).is_file():
        return 0  # the worker has not created its store yet (and polling must not create it)
    try:
        return _states(url, name).count(state)
    except (KeyError, sqlalchemy.exc.SQLAlchemyError):  # the worker is still creating the tables or the study
        return 0


def test_a_killed_run_resumes_and_loses_at_most_the_batch_in_flight(tune, tmp_path):
    out = tmp_path / "out"
    url, name = _sqlite(out), "rbf-tune-imq"
    arguments = ("--out", out, "--kernels", "imq", "--batch", 3, "--heartbeat", 1, "--robustness-draws", 0, "--quiet")
    worker = _worker("--trials", 30, *arguments, delay=0.5)
    try:
        deadline = time.monotonic() + 60
        while _count(url, name, TrialState.COMPLETE) < 6 or _count(url, name, TrialState.RUNNING) == 0:
            assert worker.poll() is None, worker.communicate()
            assert time.monotonic() < deadline, "the worker did not get going"
            time.sleep(0.05)
        worker.send_signal(signal.SIGKILL)
        worker.wait(10)
    finally:
        if worker.poll() is None:
            worker.kill()
        worker.communicate()
    complete, in_flight = _count(url, name, TrialState.COMPLETE), _count(url, name, TrialState.RUNNING)
    assert 6 <= complete < 30 and 1 <= in_flight <= 3
    assert not (out / "fronts.csv").exists()  # it died before its outputs

    # The killed worker's heartbeats become older than three beats (3 s); SQLite stamps them to
    # the second, so a beat may look up to a second younger than it is.
    time.sleep(5.0)
    assert tune("--trials", 4, *arguments) == 0
    study = optuna.load_study(study_name=name, storage=url)
    trials = study.get_trials(deepcopy=False)
    states = [t.state for t in trials]
    # the in-flight trials ended FAIL (never COMPLETE) and were queued again with their parameters
    assert states.count(TrialState.FAIL) == in_flight
    assert states.count(TrialState.COMPLETE) == complete + 4
    assert TrialState.RUNNING not in states
    failed = [t for t in trials if t.state == TrialState.FAIL]
    retried = [t for t in trials if t.system_attrs.get("failed_trial") in {f.number for f in failed}]
    # (a worker killed inside `ask` leaves a trial with only some of its parameters: the retry
    # keeps those and samples the rest)
    assert len(retried) == in_flight
    assert all(trials[t.system_attrs["failed_trial"]].params.items() <= t.params.items() for t in retried)
    assert (out / "fronts.csv").is_file() and (out / "best_imq.yaml").is_file()


def test_sigterm_marks_the_batch_in_flight_failed_at_once(tmp_path):
    out = tmp_path / "out"
    url, name = _sqlite(out), "rbf-tune-gaussian"
    worker = _worker("--trials", 30, "--out", out, "--kernels", "gaussian", "--batch", 2, "--robustness-draws", 0,
                     delay=0.5)
    deadline = time.monotonic() + 60
    while _count(url, name, TrialState.COMPLETE) < 2 or _count(url, name, TrialState.RUNNING) == 0:
        assert worker.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    worker.send_signal(signal.SIGTERM)
    _, stderr = worker.communicate(timeout=30)
    assert worker.returncode == 130, stderr
    assert "interrupted (SIGTERM)" in stderr and "Traceback" not in stderr
    states = _states(url, name)
    assert TrialState.RUNNING not in states and 1 <= states.count(TrialState.FAIL) <= 2


def _free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_optuna_dashboard_serves_the_studies(tune, tmp_path):
    out = tmp_path / "out"
    assert tune("--trials", 2, "--out", out, "--batch", 2, "--robustness-draws", 0, "--quiet") == 0
    port = _free_port()
    server = subprocess.Popen([str(BIN / "optuna-dashboard"), _sqlite(out), "--port", str(port), "--host", "127.0.0.1"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert server.poll() is None, server.communicate()[0]
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=5) as response:
                    studies = json.load(response)["study_summaries"]
                break
            except OSError:
                assert time.monotonic() < deadline, "optuna-dashboard did not answer"
                time.sleep(0.2)
        assert {s["study_name"] for s in studies} == {f"rbf-tune-{k}" for k in KERNELS}
        gaussian = next(s for s in studies if s["study_name"] == "rbf-tune-gaussian")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies/{gaussian['study_id']}", timeout=10) as response:
            detail = json.load(response)
        assert len(detail["trials"]) == 2 and detail["objective_names"] == list(OBJECTIVES)
    finally:
        server.terminate()
        server.communicate(timeout=20)


@pytest.fixture
def postgres_url():
    """A real PostgreSQL server (Debian's binaries) in a temporary data directory, on a free
    port of 127.0.0.1, run as the postgres user (initdb refuses root); stopped afterwards."""
    missing = [tool for tool in ("initdb", "pg_ctl") if not (PG_BIN / tool).is_file()]
    if missing or shutil.which("runuser") is None:
        pytest.fail(f"PostgreSQL binaries missing ({', '.join(missing) or 'runuser'} in {PG_BIN}): install "
                    "postgresql-15 (apt-get install postgresql) to run the distributed-workers test")
    root = Path(tempfile.mkdtemp(prefix="tune-pg-"))
    shutil.chown(root, "postgres", "postgres")
    data = root / "data"

    def as_postgres(*command, **kwargs):
        return subprocess.run(["runuser", "-u", "postgres", "--", *map(str, command)], capture_output=True, text=True,
                              timeout=120, cwd=root, **kwargs)

    port = _free_port()
    try:
        result = as_postgres(PG_BIN / "initdb", "-D", data, "-U", "postgres", "--auth=trust", "--no-sync")
        assert result.returncode == 0, result.stderr
        result = as_postgres(PG_BIN / "pg_ctl", "-D", data, "-l", root / "server.log", "-w", "-t", "60",
                             "-o", f"-p {port} -h 127.0.0.1 -k {root} -c fsync=off", "start")
        assert result.returncode == 0, result.stderr + (root / "server.log").read_text()
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        if (data / "postmaster.pid").exists():
            as_postgres(PG_BIN / "pg_ctl", "-D", data, "-m", "fast", "-w", "stop")
        shutil.rmtree(root, ignore_errors=True)


def test_two_workers_on_one_postgresql_store_finish_the_trials_together(postgres_url, tmp_path):
    trials = 6
    arguments = ("--trials", trials, "--storage", postgres_url, "--kernels", "gaussian,imq", "--batch", 2,
                 "--robustness-draws", 0, "--study-name", "shared", "--quiet")
    workers = [_worker(*arguments, "--out", tmp_path / f"worker{i}", delay=0.3) for i in range(2)]
    for worker in workers:
        _, stderr = worker.communicate(timeout=300)
        assert worker.returncode == 0, stderr
    # tune gives a driver-less PostgreSQL URL psycopg2, the driver the package installs
    driver_url = postgres_url.replace("postgresql://", "postgresql+psycopg2://")
    for kernel in ("gaussian", "imq"):
        study = optuna.load_study(study_name=f"shared-{kernel}", storage=driver_url)
        all_trials = study.get_trials(deepcopy=False)
        complete = [t for t in all_trials if t.state == TrialState.COMPLETE]
        assert len(all_trials) == len(complete) == 2 * trials  # none lost, none failed, none counted twice
        assert sorted(t.number for t in complete) == list(range(2 * trials))
        # each worker evaluated and told its own share
        by_worker = [t.user_attrs["worker"] for t in complete]
        assert sorted(by_worker.count(w) for w in set(by_worker)) == [trials, trials]
        assert {w.split(":")[1] for w in by_worker} == {str(w.pid) for w in workers}
    for i in range(2):  # each worker's outputs cover every complete trial it saw at its end
        assert (tmp_path / f"worker{i}" / "fronts.csv").is_file()
    last = max((tmp_path / f"worker{i}" / "report.md" for i in range(2)), key=lambda p: p.stat().st_mtime)
    assert f"| gaussian | {2 * trials} | 0 | 0 |" in last.read_text()


def test_the_controller_starts_with_a_best_params_file(tune, tmp_path):
    out = tmp_path / "out"
    assert tune("--trials", 2, "--out", out, "--kernels", "laplacian", "--batch", 2, "--robustness-draws", 0,
                "--quiet") == 0
    config = ControllerConfig.from_params_file(out / "best_laplacian.yaml")
    env = ros_env(domains_of(__file__)[0])
    process = subprocess.Popen([str(BIN / "controller"), "--ros-args", "--params-file", str(out / "best_laplacian.yaml")],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    output = []
    try:
        deadline = time.monotonic() + 60
        for line in process.stdout:
            output.append(line)
            if "controlling shoulder_joint with kernel laplacian" in line or time.monotonic() > deadline:
                break
        assert any("controlling shoulder_joint with kernel laplacian" in line for line in output), "".join(output)
        process.send_signal(signal.SIGINT)
        rest = process.communicate(timeout=30)[0]
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, "".join(output) + rest
    assert config.kernel == "laplacian" and "Traceback" not in rest


def test_help_gives_the_range_of_every_numeric_option(capsys):
    from rbf_controller.tuning.cli import ARGUMENT_RANGES, main

    with pytest.raises(SystemExit) as exited:
        main(["--help"])
    assert exited.value.code == 0
    text = " ".join(capsys.readouterr().out.split("options:", 1)[1].split())
    for name, (low, high) in ARGUMENT_RANGES.items():
        option = f"--{name.replace('_', '-')}"
        shown = f"[{low:g}, {high:g}]" if isinstance(low, float) else f"[{low}, {high}]"
        described = text.split(f"{option} {name.upper()}", 1)[1].split(" --", 1)[0]
        assert shown in described, (option, described)


@pytest.mark.parametrize("arguments, message", [
    ((), "the following arguments are required: --trials, --out"),
    (("--trials", "x", "--out", "o"), "argument --trials: invalid int value: 'x'"),
    (("--trials", "1", "--out", "o", "--bogus"), "unrecognized arguments: --bogus"),
])
def test_an_argument_error_is_one_line_with_a_pointer_to_help(capsys, arguments, message):
    from rbf_controller.tuning.cli import main

    with pytest.raises(SystemExit) as exited:
        main(list(arguments))
    assert exited.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"tune: {message} (see tune --help)"]


def test_a_run_that_would_need_more_memory_than_is_available_is_refused_before_any_trial(tune, tmp_path, capsys,
                                                                                          monkeypatch):
    from rbf_controller.tuning import cli

    monkeypatch.setattr(cli, "available_memory_bytes", lambda: 2**30)  # 1 GiB left
    out, store = tmp_path / "out", tmp_path / "store"
    store.mkdir()
    url = f"sqlite:///{store / 'tune.db'}"
    assert tune("--trials", 8, "--out", out, "--storage", url, "--duration", 600, "--batch", 8) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tune: this run needs about 4.2 GiB") and \
        "but 1.0 GiB are available" in lines[0], lines
    assert not out.exists() and list(store.iterdir()) == []  # no store, so no trial in it
    assert tune("--trials", 2, "--out", out, "--storage", url, "--duration", 10, "--batch", 2, "--quiet",
                "--robustness-draws", 0, "--kernels", "imq") == 0  # a small one fits


def test_an_out_folder_that_cannot_be_made_is_refused_before_any_trial_with_any_storage(tune, tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'tune.db'}"
    assert tune("--trials", 2, "--out", "/dev/null/x", "--storage", url) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "tune: --out /dev/null/x: cannot create the folder: Not a directory"]
    assert sorted(tmp_path.iterdir()) == []  # the store was never opened
    # the folders made for --out are removed again when the storage is refused
    assert tune("--trials", 2, "--out", tmp_path / "a" / "b" / "c", "--storage", "nosuchdb://x") == 1
    assert sorted(tmp_path.iterdir()) == []


def _read_only_refusal(tune, capsys, out, writable, url):
    # a store with trials in it, then the same store read-only
    assert tune("--trials", 2, "--out", out, "--storage", writable, "--kernels", "imq", "--batch", 2,
                "--robustness-draws", 0, "--quiet") == 0
    engine = sqlalchemy.create_engine(writable.replace("postgresql://", "postgresql+psycopg2://"))
    with engine.connect() as connection:
        before = connection.execute(sqlalchemy.text("SELECT trial_id, state FROM trials ORDER BY trial_id")).all()
    capsys.readouterr()
    assert tune("--trials", 2, "--out", out / "again", "--storage", url, "--kernels", "imq,gaussian") == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tune: cannot write to storage {url}: "), lines
    with engine.connect() as connection:
        after = connection.execute(sqlalchemy.text("SELECT trial_id, state FROM trials ORDER BY trial_id")).all()
        studies = connection.execute(sqlalchemy.text("SELECT study_name FROM studies")).scalars().all()
    assert after == before and studies == ["rbf-tune-imq"]  # no trial, no study added
    assert not (out / "again").exists()
    return lines[0]


def test_a_read_only_sqlite_store_is_refused_in_one_line(tune, tmp_path, capsys):
    path = tmp_path / "store.db"
    url = f"sqlite:///file:{path}?mode=ro&uri=true"
    # (had been 96 lines of StorageInternalError at the first write)
    line = _read_only_refusal(tune, capsys, tmp_path / "out", f"sqlite:///{path}", url)
    assert line.endswith("attempt to write a readonly database")


def test_a_read_only_postgresql_store_is_refused_in_one_line(tune, postgres_url, tmp_path, capsys):
    url = f"{postgres_url}?options=-c%20default_transaction_read_only%3Don"
    line = _read_only_refusal(tune, capsys, tmp_path / "out", postgres_url, url)
    assert line.endswith("cannot execute UPDATE in a read-only transaction")


def test_a_study_without_metric_names_is_refused_with_its_directions(tune, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    optuna.create_study(study_name="mine-imq", storage=_sqlite(out), direction="maximize")
    assert tune("--trials", 2, "--out", out, "--study-name", "mine", "--kernels", "imq") == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "with other objectives (1 unnamed: maximize); tune's are" in lines[0], lines


def _running_trial(url, name, delay, *arguments, batch: int = 1):
    """A worker started on `name`'s store with `arguments`, once it has `batch` RUNNING trials
    that all name it (their evaluation started). A trial killed before it names its worker is
    left to the age rule, so a test that expects the next run to reap at once must wait for all
    of the batch: with `any`, the batch's second trial was sometimes created but not yet named
    when the kill came (seen in the full suite: one trial left RUNNING)."""

    def named_running():
        if _count(url, name, TrialState.RUNNING) < batch:
            return False
        running = optuna.load_study(study_name=name, storage=url).get_trials(states=(TrialState.RUNNING,))
        return len(running) >= batch and all("worker" in t.user_attrs for t in running)

    worker = _worker(*arguments, delay=delay)
    deadline = time.monotonic() + 60
    while not named_running():
        assert worker.poll() is None, worker.communicate()
        assert time.monotonic() < deadline, "the worker did not get going"
        time.sleep(0.05)
    return worker


def test_a_worker_killed_by_sigkill_is_reaped_by_the_next_run_at_once(tune, tmp_path):
    """The OOM killer's SIGKILL: the next run, started at once (well within three beats of the
    default 10 s heartbeat), leaves no trial RUNNING and requeues the killed ones."""
    out = tmp_path / "out"
    url, name = _sqlite(out), "rbf-tune-imq"
    arguments = ("--out", out, "--kernels", "imq", "--batch", 2, "--robustness-draws", 0, "--quiet")
    worker = _running_trial(url, name, 30.0, "--trials", 2, *arguments, batch=2)
    worker.send_signal(signal.SIGKILL)
    worker.wait(10)
    worker.communicate()
    killed = _count(url, name, TrialState.RUNNING)
    assert killed >= 1
    assert tune("--trials", 1, *arguments) == 0
    trials = optuna.load_study(study_name=name, storage=url).get_trials(deepcopy=False)
    states = [t.state for t in trials]
    assert TrialState.RUNNING not in states and states.count(TrialState.FAIL) == killed
    assert sum("failed_trial" in t.system_attrs for t in trials) == killed  # queued again


def test_a_running_worker_s_heartbeat_reaps_a_dead_worker_s_trials_during_its_batch(tmp_path):
    out = tmp_path / "out"
    url, name = _sqlite(out), "rbf-tune-imq"
    arguments = ("--out", out, "--kernels", "imq", "--batch", 1, "--robustness-draws", 0, "--quiet",
                 "--heartbeat", 1)
    first = _running_trial(url, name, 30.0, "--trials", 1, *arguments)
    first.send_signal(signal.SIGKILL)
    first.wait(10)
    first.communicate()
    # the dead worker's trial as one of another machine's: only its silent heartbeat tells
    storage = optuna.storages.RDBStorage(url)
    (dead,) = [t for t in storage.get_all_trials(storage.get_study_id_from_name(name)) if t.state == TrialState.RUNNING]
    storage.set_trial_user_attr(dead._trial_id, "process_space", "elsewhere")
    second = _worker("--trials", 1, *arguments, delay=20.0)  # one long batch
    try:
        deadline = time.monotonic() + 15
        while _states(url, name)[dead.number] == TrialState.RUNNING:
            assert second.poll() is None, second.communicate()  # reaped while the batch runs, not at its end
            assert time.monotonic() < deadline, "the dead worker's trial stayed RUNNING"
            time.sleep(0.2)
        assert _states(url, name)[dead.number] == TrialState.FAIL
    finally:
        second.kill()
        second.communicate()
