"""The `tune` command with a cheap, deterministic evaluation, for test/test_tune.py.

`install()` makes `rbf_controller.tuning.{space,evaluate,robustness}` importable (the real
modules where they exist, the stand-in `rbf_controller.tuning._standin` where they do not) and
replaces `evaluate.evaluate` and `evaluate.evaluate_study_tuning` by the stand-in's fakes, whose
objectives are functions of the candidate's values (no simulation). Run as a script it is `tune`
with that evaluation (the tests start it as a subprocess to kill it or to run two workers);
TUNE_FAKE_DELAY=<s> makes each evaluation sleep, so that a test can kill a run mid-batch.
"""

import importlib
import sys


def install(monkeypatch=None) -> None:
    """In this process; with pytest's `monkeypatch`, undone after the test."""
    import rbf_controller.tuning as package
    from rbf_controller.tuning import _standin

    set_attribute = monkeypatch.setattr if monkeypatch else setattr
    set_module = (lambda name, module: monkeypatch.setitem(sys.modules, name, module)) if monkeypatch else \
        sys.modules.__setitem__
    for name in ("space", "evaluate", "robustness"):
        module = f"rbf_controller.tuning.{name}"
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:
            if error.name != module:
                raise
            set_module(module, _standin)
            set_attribute(package, name, _standin, raising=False) if monkeypatch else setattr(package, name, _standin)
    evaluation = sys.modules["rbf_controller.tuning.evaluate"]
    set_attribute(evaluation, "evaluate", _standin.evaluate)
    set_attribute(evaluation, "evaluate_study_tuning", _standin.evaluate_study_tuning)


if __name__ == "__main__":
    install()
    from rbf_controller.tuning.cli import main

    sys.exit(main(sys.argv[1:]))
