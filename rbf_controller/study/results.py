"""From traces to tables, figures and report: the one results pipeline.

Both paths of `experiment` (offline and through the nodes) and the `metrics` command end here:

    scored = [Scored(trace, trace_metrics(trace)) for trace in traces]
    results = Results(title, metric_tables(scored), traces, configuration, pwm_limit=...)
    results.print_tables()                    # the tables as text on stdout
    results.write_tables(out, "tables.md")    # the Markdown file and one CSV per table
    results.write_report(out)                 # figures/*.png, report.md, report.html

A trace is scored on its stamps, with the step metrics when its shape is "square", and is put
in the table of its `reference_name`, as the row `label`. Traces of several joints (the whole
arm) get a table per reference and joint, and before those a table per reference for the whole
arm (`with_whole_arm`, `core.metrics.whole_arm_metrics`). No ROS import; matplotlib only when a
report is written.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rbf_controller.core import metrics
from rbf_controller.core.naming import BASELINE
from rbf_controller.core.trace import Trace
from rbf_controller.report.tables import (
    STEP_COLUMNS,
    Table,
    definitions_markdown,
    metric_columns,
    metrics_table,
    step_table,
)
from rbf_controller.study.config import StudyConfig

# The fields the metrics need, and with them what the figures draw, by name.
METRIC_FIELDS = ("stamp", "reference", "position", "pwm")
REPORT_FIELDS = ("stamp", "reference", "position", "error", "pwm", "weight_norm")

STUDY_TITLE = "Kernel study: results"
# The row group of a trial's whole-arm metrics, beside its joints' names.
WHOLE_ARM = "whole_arm"
STEPS_TITLE = "per-step response of square-reference trials (step time from each bag's first sample)"


def trace_metrics(trace: Trace, *, pwm_recorded: bool | None = None) -> metrics.TrialMetrics:
    """The metrics of one trace, on its stamps [s] as recorded (not stamp − first stamp, which
    would move the last digits of a wall-clock-stamped bag's numbers).

    The step metrics when `trace.shape` is "square"; sat_frac at `trace.pwm_limit` (1 when not
    known). pwm_recorded False scores the trace without its PWM (RMS_PWM and sat_frac NaN);
    default: whether the trace has a pwm field. Raises ValueError (and KeyError for a field
    asked for and not recorded) when the trace cannot be scored.
    """
    if pwm_recorded is None:
        pwm_recorded = "pwm" in trace
    return metrics.trial_metrics(
        trace.stamp, trace["reference"], trace["position"], trace["pwm"] if pwm_recorded else None,
        pwm_limit=trace.pwm_limit if trace.pwm_limit is not None else 1.0, with_steps=trace.shape == "square")


@dataclass(frozen=True)
class Scored:
    """A trace and its metrics."""

    trace: Trace
    metrics: metrics.TrialMetrics


def metric_tables(scored: Sequence[Scored], *, row_header: str = "Controller",
                  baseline: Callable[[Sequence[str]], str | None] = lambda labels: BASELINE,
                  title: Callable[[str], str] = lambda reference: f"{reference} reference",
                  name_baseline: bool = False) -> list[Table]:
    """One table per `reference_name`, in order of first appearance, a row per trace (its label).

    baseline       the row Imp is relative to, from the table's labels (None: Imp undefined)
    title          the table's title from the reference name
    name_baseline  say in the title of a smooth table which row Imp is relative to
    A reference of unknown shape (an auto-detected smooth one) gets the sine / triangle columns.
    Scored traces of several joints make a table per reference and joint, named
    "<reference>_<joint>" and titled "<title>, <joint>" (WHOLE_ARM: "..., whole arm").
    """
    several_joints = len({s.trace.joint for s in scored}) > 1
    tables = []
    for reference, joint in dict.fromkeys((s.trace.reference_name, s.trace.joint) for s in scored):
        members = [s for s in scored if s.trace.reference_name == reference and s.trace.joint == joint]
        labels = [s.trace.label for s in members]
        shape = members[0].trace.shape or "sine"
        table_baseline = baseline(labels)
        heading, name = title(reference), reference
        if several_joints:
            heading += ", whole arm" if joint == WHOLE_ARM else f", {joint}"
            name = f"{reference}_{joint}"
        if name_baseline and shape != "square":
            heading += f", Imp relative to {table_baseline}" if table_baseline else ", no baseline row: Imp undefined"
        rows = metrics_table([(s.trace.label, s.metrics) for s in members], reference_shape=shape,
                             baseline=table_baseline)
        tables.append(Table(name, heading, metric_columns(shape, row_header), tuple(rows)))
    return tables


def with_whole_arm(scored: Sequence[Scored]) -> list[Scored]:
    """`scored` with, for traces of several joints, the whole arm's metrics of each trial
    (`core.metrics.whole_arm_metrics` over its joints) as joint WHOLE_ARM, before the joints' of
    each reference; unchanged for traces of one joint."""
    scored = list(scored)
    if len({s.trace.joint for s in scored}) < 2:
        return scored
    ordered = []
    for reference in dict.fromkeys(s.trace.reference_name for s in scored):
        members = [s for s in scored if s.trace.reference_name == reference]
        for label in dict.fromkeys(s.trace.label for s in members):
            joints = [s for s in members if s.trace.label == label]
            ordered.append(Scored(joints[0].trace.labelled(joint=WHOLE_ARM),
                                  metrics.whole_arm_metrics([s.metrics for s in joints])))
        ordered.extend(members)
    return ordered


def steps_table(scored: Sequence[Scored]) -> Table | None:
    """The per-step table of the square-reference traces (step time from each one's first
    stamp), or None when there is none."""
    square = [s for s in scored if s.metrics.steps is not None]
    if not square:
        return None
    rows = step_table([(s.trace.label, s.metrics.steps) for s in square],
                      origins_s=[float(s.trace.stamp[0]) for s in square])
    return Table("steps", STEPS_TITLE, STEP_COLUMNS, tuple(rows))


@dataclass(frozen=True)
class Results:
    """Everything written about a set of traces.

    title          heads the tables file and the report
    tables         in order
    traces         drawn in the figures
    configuration  Markdown: what was run or read, after the definitions
    pwm_limit      |PWM| of saturation [-], stated in the definitions
    notes          Markdown paragraphs after the tables (e.g. what "–" means)
    sources        what the numbers came from (e.g. the bags), listed in the report; None: none
    bags           bags whose parameter files (`experiment`'s params/<trial>.yaml) the report shows
    """

    title: str
    tables: tuple[Table, ...]
    traces: tuple[Trace, ...]
    configuration: str
    pwm_limit: float = 1.0
    notes: tuple[str, ...] = ()
    sources: tuple[str, ...] | None = None
    bags: tuple[Path, ...] = ()

    def tables_markdown(self) -> str:
        return "\n".join([*(table.markdown() for table in self.tables), *self.notes])

    def definitions_markdown(self) -> str:
        return definitions_markdown(pwm_limit=self.pwm_limit)

    def print_tables(self) -> None:
        for table in self.tables:
            print(table.text())

    def write_tables(self, out: Path, markdown_name: str) -> list[Path]:
        """Write <out>/<markdown_name> (title, tables, definitions, configuration) and one CSV per
        table (<table name>.csv, full precision); returns the files written."""
        out.mkdir(parents=True, exist_ok=True)
        markdown_path = out / markdown_name
        markdown_path.write_text("\n".join([f"# {self.title}\n", self.tables_markdown(), self.definitions_markdown(),
                                            self.configuration]))
        written = [markdown_path]
        for table in self.tables:
            written.append(out / f"{table.name}.csv")
            written[-1].write_text(table.csv())
        return written

    def write_report(self, out: Path) -> list[Path]:
        """Write the figures into <out>/figures and report.md / report.html into <out>; returns
        the files written."""
        from rbf_controller.report import document, figures  # matplotlib: imported only when figures are drawn

        figure_paths = figures.study_figures(self.traces, out / "figures")
        parameters = document.parameter_files_markdown(self.bags) if self.bags else ""
        written = document.write_report(
            out, tables_markdown=self.tables_markdown(), definitions_markdown=self.definitions_markdown(),
            configuration_markdown=self.configuration + (f"\n{parameters}" if parameters else ""),
            figures=figure_paths, title=self.title, sources=self.sources)
        return [*figure_paths, *written]


def configuration_markdown(study: StudyConfig) -> str:
    """The full configuration of a study run, so a reader can repeat it."""
    lines = ["## Configuration", "", f"- trial length: {study.duration:g} s at {study.controller.rate_hz:g} Hz "
             f"({study.samples} samples); kernels: {', '.join(study.kernels)}; plant model: {study.model}"]
    if study.phase_lags:
        lines.append("- phase lags [periods]: " + ", ".join(
            f"{joint} {lag:g}" for joint, lag in zip(study.controller.joints, study.phase_lags)))
    for name, reference in study.references.items():
        lines.append(f"- reference `{name}`: shape {reference.shape}, amplitude {reference.amplitude:g} rad, "
                     f"period {reference.period:g} s, offset {reference.offset:g} rad, "
                     f"start delay {reference.start_delay:g} s")
    controller = {k: v for k, v in study.controller.as_parameters().items() if k != "kernel"}
    lines.append("- controller: " + ", ".join(f"{k} = {v}" for k, v in controller.items()))
    lines.append("- plant: " + ", ".join(f"{k} = {v}" for k, v in vars(study.plant).items()))
    return "\n".join(lines) + "\n"


WHOLE_ARM_NOTE = (
    "The whole-arm tables combine each trial's joints: RMS_e = sqrt(Σ_i RMS_e,i²), the RMS of the "
    "norm of the error vector; IAE = Σ_i IAE_i; RMS_PWM = sqrt(mean_i RMS_PWM,i²), over every joint's "
    "duty; sat_frac the mean over joints; overshoot and settling the means over every step of every "
    "joint; Imp from the whole-arm RMS_e.\n")


def study_results(study: StudyConfig, traces: Sequence[Trace], bags: Sequence[Path] = ()) -> Results:
    """The results of a study's trials, offline or read from the `bags` of the node trials."""
    scored = with_whole_arm([Scored(trace, trace_metrics(trace)) for trace in traces])
    several_joints = len({trace.joint for trace in traces}) > 1
    return Results(STUDY_TITLE, tuple(metric_tables(scored)), tuple(traces), configuration_markdown(study),
                   pwm_limit=float(study.controller.pwm_limit[0]), notes=(WHOLE_ARM_NOTE,) if several_joints else (),
                   sources=tuple(str(bag) for bag in bags) or None, bags=tuple(bags))
