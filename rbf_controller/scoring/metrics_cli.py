"""`metrics`: score recorded bags with the study's metrics and write the tables.

    metrics BAG [BAG ...] [--topic /controller_state] [--joint NAME] [--baseline LABEL]
            [--shape square|triangle|sine|auto] [--pwm-limit 1.0] [--out DIR] [--report DIR] [--force]
            [--label LABEL ...]
            [--state-topic TOPIC --reference-topic TOPIC [--pwm-topic TOPIC [--pwm-joints a,b,c]]
             [--reference-start SECONDS]]
            [--steps]

Each BAG is a rosbag2 bag folder (with or without metadata.yaml) or a .mcap file holding the
controller's state topic. Each bag is one row, labelled with the bag's folder or file name unless
--label is given. A bag of several joints is scored on each (--joint: on that one only): a table
per joint and before them one for the whole arm (`study.results.with_whole_arm`), as the 4-DOF
study makes them; the Bags table and the per-step table name each row's joint. With --shape auto (the default) a bag whose reference jumps is scored as a
square-wave trial (with overshoot, settling time and saturation) and any other as a smooth one
(sine or triangle); bags of each kind get their own table. Imp is relative to the --baseline row
(default: the row labelled `none` if there is one, else the table's first row).

Raw robot bags (`ros2 bag record -s mcap /qarm/joint_states /reference /qarm/joint_pwm_cmd`, e.g.
of the vendor's controller) have no controller state. --state-topic (sensor_msgs/JointState) and
--reference-topic (trajectory_msgs/JointTrajectory), with --pwm-topic (std_msgs/Float64MultiArray)
if the commands were recorded, rebuild the trial as the controller saw it
(`bags.reader.read_raw_trial`: the reference sampled at the JointState stamps by the controller's
own lookup, the latest command at each state) and score it with the same metrics. A reference
with header stamp 0 ("start on receipt") starts where the controller started it, at its first
step with it: found from the bag's controller state (--topic) if it has it, else from the first
command after the reference; --reference-start SECONDS gives it for other controllers' bags (in
the JointState stamps' clock, from the bag's first JointState). A stamped reference starts at
its stamp. The rule when
they are given: a bag that has the state topic is read from the raw topics; a bag without it but
with the controller state (--topic) is scored from that, with one line saying so; any other bag
is an error naming the state topic. So our bag and the vendor's go in one table. Without --joint
the joints scored are those of the JointStates that the references name. Without --pwm-topic, RMS_PWM and sat_frac are "–"
(NaN in CSV): not recorded, not made up.

--steps also prints and writes the per-step table of square-reference trials: per bag and step,
step time (from the bag's first scored sample), amplitude, overshoot and settling time.

Prints the tables and writes into --out (default `<first bag>_metrics` beside the first bag, e.g.
qarm_run_metrics/ for qarm_run/): metrics.md (the tables, the metric definitions and which bag each
row came from) and one CSV per table at full precision (steps.csv with --steps); with --report DIR
also the figures and report.md / report.html, by the pipeline `experiment` uses (`study.results`).
An --out or --report folder that exists and is not empty is refused (one line, exit status 2,
nothing written) unless --force is given, as the recorder refuses an existing bag.
Bad input gives one line `metrics: <path>: <reason>` on stderr and exit status 2, never a
traceback, in bounded time and memory whatever the files hold (the "Hostile files" of
`bags.mcap_scan` and `bags.layout`); a bag cut short before its first complete message (nothing readable) exit
status 3. A bag whose recorder was killed (a file not closed) is read up to its last complete
record, with a warning per such file: the messages read and the log time of the last, the bytes
of a partial record dropped after it, and that what the recorder had not yet written is lost
and cannot be counted, at most its flush_interval of messages when the bag says so (our
recorder's `rbf_controller.recorder` metadata), an unknown amount (up to one chunk) otherwise.
No ROS needed.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rbf_controller.bags.reader import (
    CONTROLLER_STATE_TOPIC,
    BagError,
    NothingReadable,
    printable,
    raw_joints,
    read_controller_state,
    read_raw_trial,
    topics,
)
from rbf_controller.core import metrics
from rbf_controller.core.naming import BASELINE, REFERENCE_ORDER, in_study_order, split_trial_names
from rbf_controller.core.trace import Trace
from rbf_controller.study.results import (
    METRIC_FIELDS, WHOLE_ARM_NOTE, Results, Scored, metric_tables, steps_table, trace_metrics, with_whole_arm,
)

SHAPES = ("auto", *REFERENCE_ORDER)
# A square reference holds still between its jumps: at most this fraction of the sample-to-sample
# changes are jumps. Sine and triangle references change at nearly every sample.
SQUARE_MAX_CHANGE_FRACTION = 0.01
DEFAULT_STEP_THRESHOLD = 1e-6  # [rad], the step threshold of metrics.step_response

EXIT_NOTHING_READABLE = 3
TITLE = "Metrics of recorded bags"
METRICS_MARKDOWN = "metrics.md"
# The table of auto-detected sine or triangle bags (same columns); the others are named by shape.
SMOOTH = "smooth"
_SMOOTH_TITLE = "smooth reference (sine or triangle)"
NOT_RECORDED_NOTE = "–: not recorded (the bag has no PWM topic).\n"


def detect_shape(reference: np.ndarray, *, step_threshold: float = DEFAULT_STEP_THRESHOLD) -> str:
    """Return "square" if the reference (N,) [rad] jumps and holds, else "smooth".

    A jump is a sample-to-sample change larger than step_threshold [rad], the same test
    `metrics.step_response` uses to find the steps. A square wave has a few jumps and holds in
    between (at most 1 % of the changes are jumps); a smooth reference changes at nearly every
    sample, and a constant one has no steps to score.
    """
    changes = np.abs(np.diff(np.asarray(reference, dtype=float))) > step_threshold
    jumps = int(changes.sum())
    return "square" if 0 < jumps <= SQUARE_MAX_CHANGE_FRACTION * changes.size else SMOOTH


def bag_trace_metrics(trace: Trace) -> metrics.TrialMetrics:
    """Score a trace read from a bag, at its `pwm_limit`, with the steps if its shape is "square"
    (`results.trace_metrics`). It needs its stamp, reference, position, and pwm unless it is a raw
    trial recorded without its commands (RMS_PWM, sat_frac NaN).

    Raises BagError (naming the bag) when the recorded signals cannot be scored, e.g. fewer than
    2 samples, repeated stamps or non-finite values.
    """
    origin = trace.origin
    try:
        return trace_metrics(trace, pwm_recorded="pwm" in trace or origin.raw_topics is None)
    except (ValueError, KeyError) as error:
        reason = error.args[0] if error.args else error
        raise BagError(f"{origin.source}: {origin.topic}, joint {trace.joint}: {reason}") from None


def bag_metrics(
    path: str | Path,
    *,
    topic: str = CONTROLLER_STATE_TOPIC,
    joint: str | None = None,
    pwm_limit: float = 1.0,
    with_steps: bool,
) -> metrics.TrialMetrics:
    """The study's metrics of the trial recorded in the bag at `path`.

    path       a bag folder (with or without metadata.yaml) or a .mcap file
    topic      the controller-state topic, std_msgs/msg/Float64MultiArray
    joint      the joint to score, by name (default: the first, for one joint the only one)
    pwm_limit  |PWM| at which the actuator saturates [-] > 0, for sat_frac
    with_steps also score the steps (overshoot, settling time): True for a square reference

    Raises BagError with a one-line reason on any bag that cannot be read or scored.
    """
    trace = read_controller_state(path, topic=topic, joint=joint, fields=METRIC_FIELDS)
    return bag_trace_metrics(trace.labelled(pwm_limit=pwm_limit, shape="square" if with_steps else None))


# --------------------------------------------------------------------------------------------
# Command line


class _UsageError(Exception):
    """Arguments that make sense to argparse but not together (labels, baseline)."""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def parse_arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="metrics", description=__doc__.split("\n\n")[0])
    parser.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                        help="bag folder (with or without metadata.yaml) or .mcap file")
    parser.add_argument("--topic", default=CONTROLLER_STATE_TOPIC,
                        help="controller-state topic (default: %(default)s)")
    parser.add_argument("--joint", default=None,
                        help="joint to score, by name (default: every joint of the bag, each in its own "
                             "table, with a whole-arm table for several)")
    parser.add_argument("--baseline", default=None, metavar="LABEL",
                        help="row that Imp is relative to (default: `none` if present, else the first)")
    parser.add_argument("--shape", choices=SHAPES, default="auto",
                        help="reference shape; auto tells square (the reference jumps) from smooth "
                             "(default: %(default)s)")
    parser.add_argument("--pwm-limit", type=_positive_float, default=1.0,
                        help="|PWM| at which the actuator saturates, for sat_frac (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for metrics.md and the CSV files (default: <first bag>_metrics beside "
                             "the first bag)")
    parser.add_argument("--force", action="store_true",
                        help="write into --out and --report even if they exist and are not empty "
                             "(default: refuse, write nothing)")
    parser.add_argument("--report", type=Path, default=None, metavar="DIR",
                        help="also write report.md and report.html (tables, figures in DIR/figures, "
                             "definitions, parameter files found beside the bags, versions) into DIR")
    parser.add_argument("--label", nargs="+", action="extend", default=None, metavar="LABEL",
                        help="row labels, one per BAG in order (default: the bag's folder or file name)")
    parser.add_argument("--steps", action="store_true",
                        help="also print and write (steps.csv, metrics.md) the per-step table of square trials")
    raw = parser.add_argument_group(
        "raw robot topics", "score bags without the controller state from the robot's own topics; a bag "
        "without --state-topic but with --topic is scored from --topic (one line says so)")
    raw.add_argument("--state-topic", default=None, metavar="TOPIC",
                     help="sensor_msgs/msg/JointState topic, e.g. /qarm/joint_states")
    raw.add_argument("--reference-topic", default=None, metavar="TOPIC",
                     help="trajectory_msgs/msg/JointTrajectory topic the controller tracked, e.g. /reference")
    raw.add_argument("--pwm-topic", default=None, metavar="TOPIC",
                     help="std_msgs/msg/Float64MultiArray commands, one value per joint (without it "
                          "RMS_PWM and sat_frac are not recorded: –)")
    raw.add_argument("--pwm-joints", type=_joint_list, default=None, metavar="a,b,c",
                     help="the joint of each command value, for commands whose layout's dim[0].label "
                          "does not name the joints (one value needs none)")
    raw.add_argument("--reference-start", type=_finite_float, default=None, metavar="SECONDS",
                     help="where the controller started the bag's one unstamped reference (header stamp 0), "
                          "in seconds of the JointState stamps' clock from the bag's first JointState; for "
                          "bags of another controller (default: from --topic's controller state if the bag "
                          "has it, else from the first command after the reference)")
    return parser.parse_args(argv)


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def _joint_list(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(","))
    if not all(names) or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"want distinct joint names separated by commas, got {text!r}")
    return names


def _check_raw_options(args: argparse.Namespace) -> None:
    if args.state_topic is None:
        given = [option for option, value in (("--reference-topic", args.reference_topic),
                                              ("--pwm-topic", args.pwm_topic),
                                              ("--pwm-joints", args.pwm_joints),
                                              ("--reference-start", args.reference_start)) if value is not None]
        if given:
            raise _UsageError(f"{given[0]} needs --state-topic (and --reference-topic): "
                              "the raw robot topics go together")
        return
    if args.reference_topic is None:
        raise _UsageError("--state-topic needs --reference-topic: a JointState carries no reference")
    if args.pwm_joints is not None and args.pwm_topic is None:
        raise _UsageError("--pwm-joints needs --pwm-topic")


def _default_label(bag: Path) -> str:
    bag = bag.resolve() if bag.name in ("", ".", "..") else bag
    if bag.name == "metadata.yaml":
        bag = bag.parent
    return bag.stem if bag.suffix == ".mcap" else bag.name


def _labels(bags: Sequence[Path], given: Sequence[str] | None) -> list[str]:
    if given is not None:
        if len(given) != len(bags):
            raise _UsageError(f"{len(given)} --label value(s) for {len(bags)} bag(s); give one per bag")
        labels = list(given)
    else:
        labels = [_default_label(bag) for bag in bags]
        # Bags of the same name in different folders (run1/bag, run2/bag): add the folder.
        repeated = {label for label in labels if labels.count(label) > 1}
        labels = [
            f"{bag.resolve().parent.name}/{label}" if label in repeated else label
            for bag, label in zip(bags, labels)
        ]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise _UsageError(f"several bags have the label {', '.join(repeated)}; tell them apart with --label")
    return labels


def _table_baseline(labels: Sequence[str], requested: str | None) -> str | None:
    if requested is not None:
        return requested if requested in labels else None
    return BASELINE if BASELINE in labels else labels[0]


def _read_bag(bag: Path, args: argparse.Namespace) -> list[Trace]:
    """The bag's traces, one per joint scored (--joint, else every joint of the bag): from the
    raw topics if asked for and present, else the controller state."""
    # The report's figures also draw e and ‖w‖: then every field is read (a bag without them
    # still gets its figures, e from position − reference, no ‖w‖ line).
    fields = None if args.report is not None else METRIC_FIELDS
    if args.state_topic is not None:
        found = topics(bag)
        state_topic = "/" + args.state_topic.lstrip("/")
        controller_topic = "/" + args.topic.lstrip("/")
        if state_topic in found or controller_topic not in found:
            # (without either, this names the state topic and lists what the bag has)
            joints = (args.joint,) if args.joint is not None else raw_joints(
                bag, state_topic=args.state_topic, reference_topic=args.reference_topic)
            traces = []
            for joint in joints:
                trace = read_raw_trial(bag, state_topic=args.state_topic, reference_topic=args.reference_topic,
                                       pwm_topic=args.pwm_topic, joint=joint, pwm_joints=args.pwm_joints,
                                       controller_state_topic=args.topic, reference_start=args.reference_start)
                for note in trace.origin.notes:
                    about = f" ({joint})" if len(joints) > 1 else ""
                    print(printable(f"metrics: note: {bag}{about}: {note}"), file=sys.stderr)
                traces.append(trace)
            return traces
        print(f"metrics: {bag}: no {state_topic}; scoring its {controller_topic} instead", file=sys.stderr)
    first = read_controller_state(bag, topic=args.topic, joint=args.joint, fields=fields)
    if args.joint is not None:
        return [first]
    return [first, *(read_controller_state(bag, topic=args.topic, joint=joint, fields=fields)
                     for joint in first.origin.joints[1:])]


def _bag_shape(traces: Sequence[Trace], requested: str) -> str:
    """The table of a bag's traces: --shape, or "square" when every joint's reference jumps and
    holds, else SMOOTH (one table per bag, so that its joints make one whole-arm row)."""
    if requested != "auto":
        return requested
    return "square" if all(detect_shape(trace["reference"]) == "square" for trace in traces) else SMOOTH


def _score(bags: Sequence[Path], labels: Sequence[str], args: argparse.Namespace) -> list[Scored]:
    """Each bag's traces (a joint each), labelled by the bag, in the table of its shape
    (`SMOOTH` for an auto-detected smooth one), with their metrics."""
    scored = []
    for bag, label in zip(bags, labels):
        try:
            traces = _read_bag(bag, args)
        except MemoryError:  # a bag within the reader's bounds, on a machine with less memory
            raise BagError(f"{bag}: out of memory while reading it") from None
        for unclosed in traces[0].origin.unclosed_files.values():
            # A file not closed has no count of what its writer never wrote: never "lost 0 %".
            print(printable(f"metrics: warning: {unclosed.describe()}; {len(traces[0])} samples of "
                            f"{traces[0].origin.topic} kept from the bag"), file=sys.stderr)
        table = _bag_shape(traces, args.shape)
        for trace in traces:
            trace = trace.labelled(label=label, reference_name=table, shape=None if table == SMOOTH else table,
                                   pwm_limit=args.pwm_limit)
            scored.append(Scored(trace, bag_trace_metrics(trace)))
    return scored


def _group_study_bags(scored: list[Scored]) -> list[Scored]:
    """Bags of a study (named `naming.trial_name`) get one table per reference, a row per kernel
    (Imp against `none`), in the study's order.

    Only when every label has the study's form with a reference the study has, the pairs are
    distinct and the detected shape agrees with the name (a square name on a square reference);
    otherwise the bags stay as they are.
    """
    labels = list(dict.fromkeys(s.trace.label for s in scored))  # a bag of several joints: one label
    pairs = split_trial_names(labels)
    if pairs is None or any(reference not in REFERENCE_ORDER for reference, _ in pairs):
        return scored
    of_label = dict(zip(labels, pairs))
    if any((of_label[s.trace.label][0] == "square") != (s.trace.reference_name == "square") for s in scored):
        return scored
    grouped = []
    for s in scored:
        reference, kernel = of_label[s.trace.label]
        grouped.append(Scored(s.trace.labelled(label=kernel, reference_name=reference, shape=reference), s.metrics))
    return in_study_order(grouped, lambda s: s.trace)  # (stable: a bag's joints stay in order)


def _bags_markdown(scored: Sequence[Scored], args: argparse.Namespace) -> str:
    read = f"Topic `{args.topic}`"
    if args.state_topic is not None:
        read = (f"Raw robot topics where the bag has `{args.state_topic}`: the trial rebuilt from the "
                f"JointStates, the reference `{args.reference_topic}` sampled at their stamps as the controller "
                f"samples it (an unstamped one from where the controller started it), and "
                + (f"the latest command on `{args.pwm_topic}` at each state (by log time)"
                                       if args.pwm_topic else "no PWM (RMS_PWM and sat_frac: –, not recorded)")
                + f"; other bags: `{args.topic}`")
    lines = ["## Bags", "", f"{read}; shape `{args.shape}`; PWM limit {args.pwm_limit:g}.", "",
             "| Bag | Path | Topics | Table | Joint | Samples | Duration [s] |",
             "|:---|:---|:---|:---|:---|---:|---:|"]
    for s in scored:
        trace, origin = s.trace, s.trace.origin
        stamp = trace.stamp
        read_from = origin.raw_topics.describe() if origin.raw_topics else origin.topic
        lines.append(f"| {trace.label} | `{origin.source}` | {read_from} | {trace.reference_name} | {trace.joint} | "
                     f"{stamp.size} | {stamp[-1] - stamp[0]:.3f} |")
    notes = [f"- {s.trace.label}: {note}" for s in scored for note in s.trace.origin.notes]
    if notes:
        lines += ["", "Left out or assumed while rebuilding raw trials:", "", *notes]
    return "\n".join(lines) + "\n"


def _title(table: str) -> str:
    return _SMOOTH_TITLE if table == SMOOTH else f"{table} reference"


def default_out(first_bag: Path) -> Path:
    """Where the tables go without --out: `<bag name>_metrics` beside the first bag (a folder or
    an .mcap file), not the current folder."""
    bag = first_bag.resolve() if first_bag.name in ("", ".", "..") else first_bag
    if bag.name == "metadata.yaml":
        bag = bag.parent
    return bag.parent / f"{_default_label(bag)}_metrics"


def _refuse_existing_outputs(args: argparse.Namespace) -> None:
    """Like the recorder with an existing bag: an output folder that exists and is not empty is
    not written into without --force (nothing is written at all)."""
    if args.force:
        return
    for option, folder in (("--out", args.out), ("--report", args.report)):
        if folder is not None and folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
            raise _UsageError(f"{folder} ({option}) exists and is not empty; give another {option} "
                              "or --force to write into it")


def run(args: argparse.Namespace) -> int:
    _check_raw_options(args)
    labels = _labels(args.bags, args.label)
    if args.baseline is not None and args.baseline not in labels:
        raise _UsageError(f"--baseline {args.baseline} is not a bag label; labels: {', '.join(labels)}")
    if args.out is None:
        args.out = default_out(args.bags[0])
    _refuse_existing_outputs(args)
    scored = _score(args.bags, labels, args)
    if not args.label and args.shape == "auto":
        scored = _group_study_bags(scored)
    several_joints = len({s.trace.joint for s in scored}) > 1

    # Several joints: a table per joint and, first, the whole arm's, as the study makes them.
    tables = metric_tables(with_whole_arm(scored), row_header="Bag",
                           baseline=lambda labels: _table_baseline(labels, args.baseline), title=_title,
                           name_baseline=True)
    if args.steps:
        steps = steps_table([Scored(s.trace.labelled(label=f"{s.trace.label}, {s.trace.joint}"), s.metrics)
                             for s in scored] if several_joints else scored)
        if steps is not None:
            tables.append(steps)
        else:
            print("metrics: --steps: no square-reference bag, so no per-step table", file=sys.stderr)
    notes = (NOT_RECORDED_NOTE,) if any(not s.metrics.pwm_recorded for s in scored) else ()
    results = Results(
        TITLE, tuple(tables), tuple(in_study_order(s.trace for s in scored)), _bags_markdown(scored, args),
        pwm_limit=args.pwm_limit, notes=notes + ((WHOLE_ARM_NOTE,) if several_joints else ()),
        sources=tuple(dict.fromkeys(f"{s.trace.label}: {s.trace.origin.source}" for s in scored)),
        bags=tuple(args.bags))
    results.print_tables()
    writes = [(lambda: results.write_tables(args.out, METRICS_MARKDOWN), f"into {args.out}")]
    if args.report is not None:
        writes.append((lambda: results.write_report(args.report), f"the report into {args.report}"))
    for write, what in writes:
        try:
            written = write()
        except OSError as error:
            print(f"metrics: cannot write {what}: {error.strerror or error}", file=sys.stderr)
            return 1
        for path in written:
            print(f"wrote {path}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_arguments(argv)
    try:
        return run(args)
    except NothingReadable as error:
        print(f"metrics: {error}", file=sys.stderr)
        return EXIT_NOTHING_READABLE
    except (BagError, _UsageError) as error:
        print(f"metrics: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
