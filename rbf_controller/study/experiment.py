"""`experiment`: run the 12-trial kernel study and print and write its tables.

    experiment                                # through the ROS nodes, lock-step, one bag per trial
    experiment --realtime                     # through the nodes at 500 Hz on the wall clock
    experiment --offline                      # core + simulated joint, no ROS
    experiment --hardware emulator            # the one-process hardware loop on the HIL emulator, no DDS
    experiment --offline --kernels none,imq --references sine --duration 10 --out /tmp/study
    experiment --model qarm4                  # the whole 4-DOF arm (config/study_qarm4.yaml)

Writes into --out: tables.md (the three tables, the metric definitions and the configuration
used), one CSV per reference (<reference>.csv, full precision), and, unless --no-report,
figures/*.png with report.md and a self-contained report.html (tables, definitions, figures,
configuration, versions). Through the nodes it also writes bags/<trial>/ (rosbag2 MCAP bags),
params/<trial>.yaml (the exact parameter files the nodes ran with) and logs/, and the tables are
computed from the bags by the pipeline the `metrics` command uses (`study.results`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from rbf_controller.ros.environment import DOMAIN_ID_MAX, STUDY_DOMAIN_BASE, domain_range_refusal
from rbf_controller.study.config import PLANT_MODELS, STUDY_FILES, StudyConfig
from rbf_controller.study.results import REPORT_FIELDS, Results, study_results

TABLES_MARKDOWN = "tables.md"
HARDWARE_CHOICES = ("emulator",)


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def parse_arguments(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="experiment", description=__doc__.split("\n\n")[0])
    parser.add_argument("--offline", action="store_true",
                        help="run the study with the pure core and the simulated joint, without ROS")
    parser.add_argument("--hardware", choices=HARDWARE_CHOICES, default=None,
                        help="emulator: each trial through the controller inside the hardware-clocked loop "
                             "(controller hardware:=qarm_hil) on the HIL emulator's lock-step clock, no DDS "
                             "(the single link or, with --model qarm4, the arm twin)")
    parser.add_argument("--model", choices=PLANT_MODELS, default=None,
                        help="the plant: single_link (the source study's joint, config/study.yaml) or qarm4 "
                             "(the whole arm, config/study_qarm4.yaml); default: the study file's")
    parser.add_argument("--study", type=Path, default=None,
                        help="study file (default: the package's config/study.yaml, or that of --model)")
    parser.add_argument("--kernels", type=_names, default=None,
                        help="comma-separated subset of the study's kernels, e.g. none,gaussian")
    parser.add_argument("--references", type=_names, default=None,
                        help="comma-separated subset of the study's references, e.g. square,sine")
    parser.add_argument("--duration", type=float, default=None, help="trial length [s] (default: the study's, 62 s)")
    parser.add_argument("--realtime", action="store_true",
                        help="through the nodes at 500 Hz on the wall clock instead of lock-step")
    parser.add_argument("--parallel", type=int, default=3,
                        help="lock-step trials run at the same time, each in its own ROS domain (default: 3); with "
                             "--hardware: worker processes, at most one per core")
    parser.add_argument("--domain-base", type=int, default=STUDY_DOMAIN_BASE,
                        help=f"ROS_DOMAIN_ID of the first trial; trial i uses base + i, all in 0-{DOMAIN_ID_MAX} "
                             f"(default: {STUDY_DOMAIN_BASE})")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: results/offline or results/nodes)")
    parser.add_argument("--quiet", action="store_true", help="no progress or file list on stderr")
    parser.add_argument("--no-report", action="store_true",
                        help="tables only: no figures, no report.md / report.html")
    return parser.parse_args(argv)


def _progress_printer(total_trials: int, duration: float):
    """Progress on stderr: one updating line on a terminal, a line every 25 % in a log."""
    started = time.perf_counter()
    interactive = sys.stderr.isatty()
    last_quarter = [0]

    def progress(done: int, total: int) -> None:
        percent = 100 * done // total
        if not interactive and percent < 25 * (last_quarter[0] + 1):
            return
        last_quarter[0] = percent // 25
        text = (f"  {total_trials} trials: {done * duration / total:5.1f} / {duration:g} s simulated "
                f"({percent:3d} %, {time.perf_counter() - started:4.1f} s)")
        if interactive:
            print("\r" + text, end="\n" if done >= total else "", file=sys.stderr, flush=True)
        else:
            print(text, file=sys.stderr, flush=True)

    return progress


def _trial_counter():
    """Progress on stderr for trials that finish one by one (the arm's)."""
    started = time.perf_counter()

    def progress(done: int, total: int) -> None:
        print(f"  [{done:2d}/{total}] trials done ({time.perf_counter() - started:5.1f} s)", file=sys.stderr, flush=True)

    return progress


def run_offline(study: StudyConfig, out: Path, quiet: bool = False, with_report: bool = True) -> Results:
    trials = study.trials()
    if not quiet:
        print(f"Offline study ({study.model}): {len(study.references)} reference(s) x {len(study.kernels)} "
              f"controller(s), {study.duration:g} s each", file=sys.stderr)
    progress = None
    if not quiet and study.model == "qarm4":
        progress = _trial_counter()
    elif not quiet:
        progress = _progress_printer(len(trials), study.duration)
    results = study_results(study, study.simulate(progress))
    _write(results, out, quiet, with_report)
    return results


def run_hardware_loop(study: StudyConfig, out: Path, quiet: bool = False, with_report: bool = True,
                      workers: int = 1) -> Results:
    """The study through the one-process hardware loop on the emulator (study.hil_trials), in
    `workers` processes."""
    from rbf_controller.study.hil_trials import run_trials

    trials = study.trials()
    if not quiet:
        print(f"Study through the hardware loop (HIL emulator, lock-step): {len(trials)} trials of "
              f"{study.duration:g} s, {workers} process(es)", file=sys.stderr)

    def progress(done: int, total: int, seconds: float) -> None:
        if not quiet:
            print(f"  [{done:2d}/{total}] {trials[done - 1].name:20s} ({seconds:5.1f} s)", file=sys.stderr, flush=True)

    results = study_results(study, run_trials(study, quiet, progress, workers))
    _write(results, out, quiet, with_report)
    return results


def run_nodes(study: StudyConfig, out: Path, *, realtime: bool, parallel: int, domain_base: int,
              quiet: bool = False, with_report: bool = True) -> Results:
    """The study through the nodes, then the tables (and the report) from the bags."""
    from rbf_controller.bags.reader import read_controller_state  # the bag reader: no ROS import
    from rbf_controller.study.node_trials import run_trials

    trials = study.trials()
    mode = "real time (500 Hz wall clock)" if realtime else f"lock-step, {max(1, parallel)} at a time"
    if not quiet:
        print(f"Study through the nodes: {len(trials)} trials of {study.duration:g} s, {mode}", file=sys.stderr)
    started = time.perf_counter()

    def progress(result, done, total):
        if not quiet:
            print(f"  [{done:2d}/{total}] {result.trial.name:20s} {result.steps} steps in {result.wall_seconds:6.1f} s "
                  f"({result.steps / result.wall_seconds:5.0f} steps/s)", file=sys.stderr, flush=True)

    node_results = run_trials(study, out, realtime=realtime, parallel=parallel, domain_base=domain_base,
                              progress=progress)
    if not quiet:
        print(f"  all trials in {time.perf_counter() - started:.1f} s; scoring the bags", file=sys.stderr)
    traces = []
    for result in node_results:
        trial = result.trial
        for joint_index, joint in enumerate(trial.controller.joints):
            trace = read_controller_state(result.bag, joint=joint, fields=REPORT_FIELDS)
            if joint_index == 0 and len(trace) < study.samples:
                # Lock-step loses nothing by design; in real time a stalled machine skips samples.
                print(f"warning: {result.bag} holds {len(trace)} of {study.samples} control steps "
                      f"({study.samples - len(trace)} missing); its metrics cover only the recorded ones",
                      file=sys.stderr)
            traces.append(trace.labelled(**trial.trace_labels(joint_index)))
    results = study_results(study, traces, bags=[result.bag for result in node_results])
    _write(results, out, quiet, with_report)
    return results


def _write(results: Results, out: Path, quiet: bool, with_report: bool) -> None:
    """Print the tables; write them, and the figures and report unless not `with_report`."""
    results.print_tables()
    _say_written(results.write_tables(out, TABLES_MARKDOWN), quiet)
    if with_report:
        _say_written(results.write_report(out), quiet)


def _say_written(paths: list[Path], quiet: bool) -> None:
    if not quiet:
        for path in paths:
            print(f"wrote {path}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = parse_arguments(argv)
    try:
        study = StudyConfig.from_file(args.study or config_file(STUDY_FILES[args.model or "single_link"]))
        if args.model is not None and study.model != args.model:
            raise ConfigError(f"--model {args.model}, but {args.study} is a study of model {study.model}")
        study = study.subset(args.kernels, args.references, args.duration)
    except (ConfigError, FileNotFoundError) as error:
        print(f"experiment: {error}", file=sys.stderr)
        return 2
    if args.offline and args.realtime:
        print("experiment: --offline and --realtime exclude each other", file=sys.stderr)
        return 2
    if args.hardware is not None and (args.offline or args.realtime):
        print("experiment: --hardware runs the loop in process on the emulator's lock-step clock; it excludes "
              "--offline and --realtime", file=sys.stderr)
        return 2
    out = args.out or Path("results") / (("offline" if args.offline else "hardware_emulator" if args.hardware
                                          else "nodes")
                                         + ("" if study.model == "single_link" else f"_{study.model}"))
    if args.offline:
        run_offline(study, out, args.quiet, with_report=not args.no_report)
        return 0
    if args.hardware is not None:
        workers = max(1, min(args.parallel, os.cpu_count() or 1))
        run_hardware_loop(study, out, args.quiet, with_report=not args.no_report, workers=workers)
        return 0
    from rbf_controller.study.node_trials import TrialFailed  # imported here: the offline path must not need ROS

    refusal = domain_range_refusal(args.domain_base, len(study.trials()))
    if refusal is not None:
        print(f"experiment: {refusal}", file=sys.stderr)
        return 2
    try:
        run_nodes(study, out, realtime=args.realtime, parallel=args.parallel, domain_base=args.domain_base,
                  quiet=args.quiet, with_report=not args.no_report)
    except TrialFailed as error:
        print(f"experiment: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
