"""The report: report.md links the figures beside it; report.html is self-contained (figures as
data URIs, tables as HTML tables) and carries the definitions, the configuration and the versions."""

from __future__ import annotations

import base64
import importlib.metadata
import re
from pathlib import Path

import pytest

from rbf_controller.report import figures

from rbf_controller.report import document as report
from rbf_controller.report.tables import definitions_markdown
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
from rbf_controller.study.results import configuration_markdown, study_results

from conftest import CONFIG

TITLE = "Kernel study: results"


@pytest.fixture(scope="module")
def study_run(tmp_path_factory):
    """A 4 s study: its tables as Markdown, its figures in out/figures, and the study."""
    out = tmp_path_factory.mktemp("study")
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(duration=4)
    traces = simulate(study.trials(), study.plant, study.samples)
    tables_markdown = study_results(study, traces).tables_markdown()
    paths = figures.study_figures(traces, out / "figures")
    return out, study, tables_markdown, paths


def _write(out, study, tables_markdown, paths, **options):
    return report.write_report(
        out, tables_markdown=tables_markdown,
        definitions_markdown=definitions_markdown(pwm_limit=study.controller.pwm_limit[0]),
        configuration_markdown=configuration_markdown(study), figures=paths, title=TITLE, **options)


def test_report_md_links_every_figure_that_exists_by_relative_path(study_run):
    out, study, tables_markdown, paths = study_run
    missing = out / "figures" / "never_written.png"
    written = _write(out, study, tables_markdown, [*paths, missing], sources=["bags/square_none"])
    assert written == [out / "report.md", out / "report.html"]
    text = written[0].read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert links == [f"figures/{p.name}" for p in paths]
    for link in links:
        assert not Path(link).is_absolute() and (out / link).is_file()
    assert "never_written" not in text
    assert text.startswith(f"# {TITLE}\n")
    for heading in ("## Results", "## Figures", "## Metric definitions", "## Configuration", "## Sources", "## Versions"):
        assert heading in text
    assert "`bags/square_none`" in text


def test_a_figure_outside_the_report_folder_is_copied_beside_it(study_run, tmp_path):
    _, study, tables_markdown, paths = study_run
    out = tmp_path / "report"
    _write(out, study, tables_markdown, paths[:1])
    assert (out / "figures" / paths[0].name).read_bytes() == paths[0].read_bytes()
    assert f"](figures/{paths[0].name})" in (out / "report.md").read_text()


def test_report_html_is_self_contained_with_tables_definitions_and_versions(study_run):
    out, study, tables_markdown, paths = study_run
    _write(out, study, tables_markdown, paths, command=["experiment", "--offline", "--duration", "4"])
    page = (out / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")

    sources = re.findall(r'<img [^>]*src="([^"]+)"', page)
    assert len(sources) == len(paths)
    for source, path in zip(sources, paths):
        assert source.startswith("data:image/png;base64,")
        assert base64.b64decode(source.split(",", 1)[1]) == path.read_bytes()
    assert not re.search(r'(src|href)="(?!data:)', page)  # nothing to fetch

    assert page.count("<table>") == 3
    for header in ("RMS_e [deg]", "IAE [deg·s]", "RMS_PWM [-]", "Imp [%]", "Overshoot [%]", "Settling [s]",
                   "sat_frac [-]"):
        assert f">{header}</th>" in page
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", page)
    for controller in ("none", "gaussian", "laplacian", "imq"):
        assert cells.count(controller) == 3
    assert "<h3" in page and "square reference</h3>" in page

    assert "Metric definitions" in page and "Settling time [s]" in page and "Overshoot [%]" in page
    assert "<li><code>RMS_e = sqrt((1/T) ∫ e² dt) = sqrt(mean(e²))</code> [deg]" in page
    assert "torque_per_pwm" in page and "viscous_friction" in page  # controller and plant

    version = importlib.metadata.version("rbf_controller")
    assert f"rbf_controller: <code>{version}" in page
    assert f"matplotlib: <code>{importlib.metadata.version('matplotlib')}</code>" in page
    assert "Python: <code>3." in page
    assert re.search(r"ROS 2: <code>jazzy", page)
    assert "experiment --offline --duration 4" in page


def test_versions_name_the_package_python_ros_and_libraries():
    found = report.versions(["metrics", "a b", "--report", "out"])
    assert found["rbf_controller"].startswith(importlib.metadata.version("rbf_controller"))
    assert found["ROS 2"].startswith("jazzy") and "rclpy" in found["ROS 2"]
    assert found["numpy"] == importlib.metadata.version("numpy")
    assert found["command"] == "metrics 'a b' --report out"


def test_markdown_converter_handles_tables_lists_code_and_inline_markup():
    markdown = """\
## A & B

Text with `a < b`, **bold**, *emphasis* and RMS_e_deg <b>raw</b>
on two lines.

| Name | Value [%] |
|:---|---:|
| a\\|b | 1.5 |

- item one
  continued
    - nested
- item `two`

```yaml
key: <value>
```

![Figure 1: x](figures/x.png)
"""
    page = report.markdown_to_html(markdown, lambda link: "data:" + link)
    assert '<h2 id="a-b">A &amp; B</h2>' in page
    assert ("<p>Text with <code>a &lt; b</code>, <strong>bold</strong>, <em>emphasis</em> and RMS_e_deg "
            "&lt;b&gt;raw&lt;/b&gt;\non two lines.</p>") in page  # raw HTML is text
    assert '<th style="text-align: left;">Name</th>\n<th style="text-align: right;">Value [%]</th>' in page
    assert '<td style="text-align: left;">a|b</td>\n<td style="text-align: right;">1.5</td>' in page
    assert re.search(r"<li>item one\s+continued<ul>\s*<li>nested</li>\s*</ul>\s*</li>", page)
    assert "<li>item <code>two</code></li>" in page
    assert '<pre><code class="language-yaml">key: &lt;value&gt;\n</code></pre>' in page
    assert '<img alt="Figure 1: x" src="data:figures/x.png">' in page


def test_parameter_files_beside_experiment_bags_show_shared_values_once_and_the_differences(tmp_path):
    for name, kernel in (("sine_imq", "imq"), ("sine_none", "none")):
        (tmp_path / "bags" / name).mkdir(parents=True)
        (tmp_path / "params").mkdir(exist_ok=True)
        (tmp_path / "params" / f"{name}.yaml").write_text(
            f"controller:\n  ros__parameters:\n    kernel: {kernel}\n    mu: 100.0\n    joints: [a]\n"
            f"reference:\n  ros__parameters:\n    shape: sine\n")
    (tmp_path / "bags" / "other").mkdir()
    bag_paths = [tmp_path / "bags" / name for name in ("sine_imq", "sine_none", "other")]
    text = report.parameter_files_markdown(bag_paths)
    shared = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    assert shared == ("controller:\n  ros__parameters:\n    mu: 100.0\n    joints:\n    - a\n"
                      "reference:\n  ros__parameters:\n    shape: sine\n")
    assert "| File | `controller.kernel` |" in text
    assert "| `sine_imq.yaml` | `imq` |" in text and "| `sine_none.yaml` | `none` |" in text
    assert "No parameter file found for" in text and "other" in text
    assert report.parameter_files_markdown([tmp_path / "bags" / "other"]) == ""
    page = report.markdown_to_html(text)
    assert page.count("<table>") == 1 and "<pre><code" in page
