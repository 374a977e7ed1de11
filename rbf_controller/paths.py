"""Where the package's installed files are, in every layout it is used from.

- the source tree (editable install in .venv): <repo>/config
- a colcon install or a plain pip install: <prefix>/share/rbf_controller/config, where <prefix> is
  four levels above this file (<prefix>/lib/python3.X/site-packages/rbf_controller/paths.py)
- the running interpreter's prefix, for wheels installed into a virtual environment.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

PACKAGE = "rbf_controller"


@functools.cache
def config_dir() -> Path:
    """The folder holding controller.yaml, plant.yaml and study.yaml. Looked up once per process
    (where the package is installed does not change while it runs): the search was 0.1 ms, paid
    twice by each validation of a controller config with model urdf, on its control thread."""
    here = Path(__file__).resolve()
    candidates = [
        here.parents[1] / "config",
        here.parents[4] / "share" / PACKAGE / "config" if len(here.parents) > 4 else None,
        Path(sys.prefix) / "share" / PACKAGE / "config",
    ]
    for candidate in candidates:
        if candidate is not None and (candidate / "study.yaml").is_file():
            return candidate
    raise FileNotFoundError(
        f"cannot find the {PACKAGE} config folder; looked in: "
        + ", ".join(str(c) for c in candidates if c is not None)
    )


def config_file(name: str) -> Path:
    return config_dir() / name


def urdf_file(name: str) -> Path:
    """A robot description shipped with the package (urdf/ beside config/, installed to
    share/rbf_controller/urdf)."""
    return config_dir().parent / "urdf" / name


def resolve_urdf(name_or_path: str) -> Path:
    """`name_or_path` as given when it is a path (it holds a "/"), else the package's URDF of that
    name (e.g. "qarm.urdf")."""
    return Path(name_or_path) if "/" in name_or_path else urdf_file(name_or_path)
