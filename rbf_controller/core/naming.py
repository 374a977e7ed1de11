"""The study's names and orders, each defined once.

    CONTROLLER_ORDER   the study's controllers in table, legend and drawing order: the baseline
                       `none` first, then the kernels in `core.kernels.KERNEL_NAMES` order
    REFERENCE_ORDER    the study's references, named after their shapes, in table order
                       (`core.trajectories.SHAPES`)
    trial_name         "<reference>_<kernel>": the name of a trial, of its bag and parameter file
    split_trial_names  the inverse, for a set of bag labels
    bag_folder, parameter_file, LOGS_FOLDER
                       where `experiment` through the nodes puts a trial's files under its --out:
                       bags/<trial>/, params/<trial>.yaml, logs/<trial>.<node>.log

Tables, figures, the node trials and the `metrics` command all take these from here. They are a
fact of the trial (its kernel and reference), not of the study pipeline, so they live in core/,
where both report/ and study/ import them from below.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TypeVar

from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.trajectories import SHAPES

BASELINE = "none"
CONTROLLER_ORDER: tuple[str, ...] = (BASELINE, *(name for name in KERNEL_NAMES if name != BASELINE))
REFERENCE_ORDER: tuple[str, ...] = SHAPES

_TRIAL_NAME = re.compile(r"^(?P<reference>.+)_(?P<kernel>" + "|".join(map(re.escape, KERNEL_NAMES)) + r")$")


def trial_name(reference_name: str, kernel: str) -> str:
    """The name of the trial of `kernel` on the reference `reference_name`, e.g. "square_imq"."""
    return f"{reference_name}_{kernel}"


BAGS_FOLDER, PARAMS_FOLDER, LOGS_FOLDER = "bags", "params", "logs"


def bag_folder(out: Path, name: str) -> Path:
    """The bag of trial `name` under `experiment`'s output folder `out`."""
    return out / BAGS_FOLDER / name


def parameter_file(out: Path, name: str) -> Path:
    """The parameter file the nodes of trial `name` ran with, under `out`."""
    return out / PARAMS_FOLDER / f"{name}.yaml"


def parameter_file_of_bag(bag: Path) -> Path:
    """The parameter file beside a bag written by `experiment` (the bag's folder, its
    metadata.yaml or one of its .mcap files)."""
    folder = bag.parent if bag.suffix in (".mcap", ".yaml") else bag
    return parameter_file(folder.parent.parent, folder.name)


def split_trial_names(labels: Sequence[str]) -> list[tuple[str, str]] | None:
    """(reference name, kernel) per label named by `trial_name`, e.g. "square_imq" -> (square, imq).

    A folder prefix is ignored ("run2/square_imq"). All or nothing: None unless every label has
    that form and the pairs are distinct (two bags of one trial cannot be told apart by the pair).
    """
    matches = [_TRIAL_NAME.match(label.rsplit("/", 1)[-1]) for label in labels]
    if not all(matches):
        return None
    pairs = [(match["reference"], match["kernel"]) for match in matches]
    return pairs if len(set(pairs)) == len(pairs) else None


def kernel_in_label(label: str) -> str | None:
    """The kernel named in a controller label ("imq", "square_imq", "run2/none"), or None."""
    for token in reversed(re.split(r"[^a-z0-9]+", label.lower())):
        if token in KERNEL_NAMES:
            return token
    return None


def controller_rank(label: str) -> int:
    """Position of a controller label in CONTROLLER_ORDER (by the kernel it names); others last."""
    kernel = kernel_in_label(label)
    return CONTROLLER_ORDER.index(kernel) if kernel is not None else len(CONTROLLER_ORDER)


T = TypeVar("T")


def in_study_order(items: Iterable[T], trace: Callable[[T], object] = lambda item: item) -> list[T]:
    """Items in the study's order of their `trace(item)` (anything with `reference_name` and
    `label`, e.g. a Trace): references as in REFERENCE_ORDER (others after, in order of first
    appearance), then controllers as in CONTROLLER_ORDER (others last, as given). For bags given
    in any order (e.g. alphabetical)."""
    items = list(items)
    seen = list(dict.fromkeys(trace(item).reference_name for item in items))

    def rank(item: T) -> tuple[int, int, int]:
        of = trace(item)
        if of.reference_name in REFERENCE_ORDER:
            return REFERENCE_ORDER.index(of.reference_name), 0, controller_rank(of.label)
        return len(REFERENCE_ORDER), seen.index(of.reference_name), controller_rank(of.label)

    return sorted(items, key=rank)
