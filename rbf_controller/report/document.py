"""The study's report: one Markdown file with the figures beside it, and one self-contained HTML.

    write_report(out_dir, tables_markdown=..., definitions_markdown=..., configuration_markdown=...,
                 figures=[...], title=..., sources=[...])

writes `report.md`, which links the figures by relative path, and `report.html`, which embeds
them as base64 PNG data URIs and renders the Markdown tables as HTML tables, so it can be mailed
or archived as one file. Sections: results (the tables), figures, metric definitions,
configuration, sources (e.g. the bags) and versions (package, Python, ROS, libraries, command
line), so a reader can tell what produced the numbers and re-run it.

The HTML is rendered by Python-Markdown (the `markdown` package, with its tables, fenced-code and
table-of-contents extensions). No ROS import: versions come from package metadata.
"""

from __future__ import annotations

import base64
import html
import importlib.metadata
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import markdown
import yaml
from markdown.treeprocessors import Treeprocessor

from rbf_controller.core.naming import parameter_file_of_bag
from rbf_controller.report.figures import figure_caption

REPORT_MARKDOWN = "report.md"
REPORT_HTML = "report.html"
PACKAGE = "rbf_controller"
# Distributions whose name carries the ROS distro, most likely first.
_ROS_DISTROS = ("jazzy", "kilted", "rolling", "humble", "iron")
_LIBRARIES = ("numpy", "matplotlib", "PyYAML", "mcap", "Markdown")


# --------------------------------------------------------------------------------------------
# Versions


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_revision(folder: Path) -> str | None:
    """`<short hash>` (with `, modified` when the work tree differs), or None outside git."""
    try:
        head = subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=3)
        if head.returncode != 0:
            return None
        status = subprocess.run(["git", "-C", str(folder), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=3)
    except (OSError, subprocess.SubprocessError):
        return None
    revision = head.stdout.strip()
    return revision + (", modified" if status.returncode == 0 and status.stdout.strip() else "")


def versions(command: Sequence[str] | None = None) -> dict[str, str]:
    """What produced the report, as {name: value}, for the Versions section.

    command  the command line (default sys.argv)
    """
    result = {}
    package = _version(PACKAGE) or "unknown (not installed)"
    revision = _git_revision(Path(__file__).resolve().parent)
    result[PACKAGE] = package + (f" (git {revision})" if revision else "")
    result["Python"] = f"{platform.python_version()} ({platform.python_implementation()}, {sys.executable})"

    distro = os.environ.get("ROS_DISTRO") or None
    rclpy = None
    for name in _ROS_DISTROS:
        rclpy = _version(f"ros-{name}-rclpy")
        if rclpy:
            distro = distro or name
            rclpy = f"{rclpy} (ros-{name}-rclpy)"
            break
    if rclpy is None:
        for name in ("ros-rclpy", "rclpy"):
            if _version(name):
                rclpy = f"{_version(name)} ({name})"
                break
    result["ROS 2"] = (distro or "unknown distro") + (f", rclpy {rclpy}" if rclpy else ", rclpy not installed")
    for library in _LIBRARIES:
        result[library] = _version(library) or "not installed"
    result["platform"] = platform.platform()
    arguments = list(sys.argv if command is None else command)
    result["command"] = shlex.join(arguments) if arguments else "(unknown)"
    result["working directory"] = os.getcwd()
    return result


def versions_markdown(command: Sequence[str] | None = None) -> str:
    lines = ["## Versions", ""]
    for name, value in versions(command).items():
        lines.append(f"- {name}: `{value}`")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Parameter files beside bags


def _flatten(tree: object, prefix: str = "") -> dict[str, object]:
    if isinstance(tree, dict) and tree:
        flat: dict[str, object] = {}
        for key, value in tree.items():
            flat.update(_flatten(value, f"{prefix}{key}/"))
        return flat
    return {prefix.rstrip("/"): tree}


def _unflatten(flat: dict[str, object]) -> dict:
    tree: dict = {}
    for key, value in flat.items():
        *parents, leaf = key.split("/")
        node = tree
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value
    return tree


def _cell(value: object) -> str:
    text = yaml.safe_dump(value, default_flow_style=True).strip()
    text = text[:-4].strip() if text.endswith("...") else text
    return "`" + text.replace("|", "\\|") + "`"


def parameter_files_markdown(bags: Sequence[str | Path]) -> str:
    """The parameter files the nodes ran with, for bags written by `experiment`.

    `experiment` writes <out>/bags/<trial>/ and <out>/params/<trial>.yaml. The values every file
    shares are shown once, as YAML, and a table gives, per file, the values that differ (the
    kernel, the reference, the bag's path...), so the section stays short and complete. Bags
    without such a file are listed. Returns "" when no bag has one.
    """
    found: dict[Path, dict] = {}
    verbatim: list[Path] = []
    missing = []
    for bag in bags:
        params = parameter_file_of_bag(Path(bag))
        if not params.is_file():
            missing.append(str(bag))
            continue
        try:
            document = yaml.safe_load(params.read_text())
        except yaml.YAMLError:
            document = None
        if isinstance(document, dict):
            found[params] = _flatten(document)
        else:
            verbatim.append(params)
    if not found and not verbatim:
        return ""
    lines = ["## Parameter files of the nodes", ""]
    if found:
        keys = list(dict.fromkeys(key for flat in found.values() for key in flat))
        sentinel = object()
        shared = {key: next(iter(found.values())).get(key, sentinel) for key in keys}
        shared = {key: value for key, value in shared.items() if value is not sentinel and all(
            flat.get(key, sentinel) == value for flat in found.values())}
        differing = [key for key in keys if key not in shared]
        lines += [f"{len(found)} file(s), in `{_common_folder(list(found))}`. Values shared by all of them:", "",
                  "```yaml", yaml.safe_dump(_unflatten(shared), sort_keys=False).rstrip(), "```", ""]
        if differing:
            columns = [key.replace("/ros__parameters/", ".") for key in differing]
            lines += ["Values that differ between the files:", "",
                      "| File | " + " | ".join(f"`{c}`" for c in columns) + " |",
                      "|:---|" + "|".join(":---" for _ in columns) + "|"]
            for path, flat in found.items():
                cells = [_cell(flat[key]) if key in flat else "—" for key in differing]
                lines.append(f"| `{path.name}` | " + " | ".join(cells) + " |")
            lines.append("")
    for path in verbatim:
        lines += [f"`{path}`:", "", "```yaml", path.read_text().rstrip(), "```", ""]
    if missing:
        lines.append("No parameter file found for: " + ", ".join(f"`{m}`" for m in missing))
    return "\n".join(lines).rstrip() + "\n"


def _common_folder(paths: Sequence[Path]) -> str:
    return os.path.commonpath([str(p.parent) for p in paths])


# --------------------------------------------------------------------------------------------
# Markdown


def _section(markdown: str, heading: str) -> str:
    """`markdown` under `## heading`, unless it starts with a section heading (# or ##) of its own."""
    text = markdown.strip("\n")
    if re.match(r"#{1,2} ", text):
        return text + "\n"
    return f"## {heading}\n\n{text}\n"


def _place_figures(out_dir: Path, figures: Sequence[str | Path]) -> list[tuple[str, Path]]:
    """(relative link, file) for each figure that exists; one outside out_dir is copied in."""
    placed = []
    root = out_dir.resolve()
    for figure in figures:
        path = Path(figure)
        if not path.is_file():
            continue
        resolved = path.resolve()
        if not resolved.is_relative_to(root):
            target = out_dir / "figures" / path.name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)
            resolved = target.resolve()
        placed.append((resolved.relative_to(root).as_posix(), resolved))
    return placed


def report_markdown(*, title: str, tables_markdown: str, definitions_markdown: str, configuration_markdown: str,
                    figure_links: Sequence[str], sources: Sequence[str] | None = None,
                    command: Sequence[str] | None = None) -> str:
    """The report as Markdown; figure_links are paths relative to the report."""
    sections = [f"# {title}\n"]
    sections.append(_section(tables_markdown, "Results"))
    if figure_links:
        lines = ["## Figures", ""]
        for number, link in enumerate(figure_links, 1):
            lines += [f"![Figure {number}: {Path(link).stem}]({link})", "",
                      f"*Figure {number}. {figure_caption(link)}*", ""]
        sections.append("\n".join(lines))
    sections.append(_section(definitions_markdown, "Metric definitions"))
    sections.append(_section(configuration_markdown, "Configuration"))
    if sources:
        sections.append("## Sources\n\n" + "\n".join(f"- `{source}`" for source in sources) + "\n")
    sections.append(versions_markdown(command))
    return "\n".join(sections)


# --------------------------------------------------------------------------------------------
# Markdown to HTML


class _ImageSources(Treeprocessor):
    """Replaces each image's src by image_source(src), e.g. a data URI."""

    def __init__(self, md: markdown.Markdown, image_source: Callable[[str], str]) -> None:
        super().__init__(md)
        self.image_source = image_source

    def run(self, root) -> None:
        for image in root.iter("img"):
            image.set("src", self.image_source(image.get("src", "")))


def markdown_to_html(text: str, image_source: Callable[[str], str] | None = None) -> str:
    """Convert Markdown to an HTML fragment (Python-Markdown with pipe tables, fenced code and
    heading ids); image_source maps an image link to a src.

    Raw HTML in the text is shown as text, not passed through: labels and paths come from file
    names, which may hold anything.
    """
    converter = markdown.Markdown(extensions=["tables", "fenced_code", "toc"], output_format="html")
    converter.preprocessors.deregister("html_block")
    converter.inlinePatterns.deregister("html")
    if image_source is not None:
        converter.treeprocessors.register(_ImageSources(converter, image_source), "image_sources", 0)
    return converter.convert(text)


_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1240px;
       margin: 2em auto; padding: 0 1.5em; line-height: 1.45; color: #1a1a1a; }
h1 { border-bottom: 2px solid #ccc; padding-bottom: .3em; }
h2 { border-bottom: 1px solid #ddd; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .8em 0 1.4em; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #c8c8c8; padding: .3em .7em; }
thead th { background: #f0f0f0; }
tbody tr:nth-child(even) { background: #fafafa; }
code { background: #f3f3f3; padding: 0 .25em; border-radius: 3px; font-size: 92%; }
pre { background: #f6f6f6; padding: .8em; overflow-x: auto; }
pre code { background: none; padding: 0; }
img { max-width: 100%; height: auto; border: 1px solid #e0e0e0; }
"""


def report_html(text: str, title: str, base: Path) -> str:
    """A self-contained HTML page: images under `base` are embedded as data URIs."""

    def embed(link: str) -> str:
        path = base / link
        if path.is_file() and path.suffix.lower() == ".png":
            return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
        return link

    body = markdown_to_html(text, embed)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n")


# --------------------------------------------------------------------------------------------
# Entry point


def write_report(out_dir: str | Path, *, tables_markdown: str, definitions_markdown: str,
                 configuration_markdown: str, figures: Sequence[str | Path], title: str,
                 sources: Sequence[str] | None = None, command: Sequence[str] | None = None) -> list[Path]:
    """Write report.md and report.html into out_dir; returns [report.md, report.html].

    tables_markdown         the results tables (Markdown, e.g. from report.tables)
    definitions_markdown    the metric definitions (tables.definitions_markdown)
    configuration_markdown  the full configuration (controller, plant, references)
    figures                 PNG files; those that exist are linked (copied into out_dir/figures
                            first if they lie outside out_dir), in this order
    title                   the report's title
    sources                 what the numbers came from (e.g. bag paths), listed; None for none
    command                 the command line to state (default sys.argv)
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    placed = _place_figures(out_dir, figures)
    text = report_markdown(
        title=title, tables_markdown=tables_markdown, definitions_markdown=definitions_markdown,
        configuration_markdown=configuration_markdown, figure_links=[link for link, _ in placed],
        sources=sources, command=command)
    markdown_path = out_dir / REPORT_MARKDOWN
    markdown_path.write_text(text, encoding="utf-8")
    html_path = out_dir / REPORT_HTML
    html_path.write_text(report_html(text, title, out_dir), encoding="utf-8")
    return [markdown_path, html_path]
