"""ROS domains: each file that uses ROS has its own range in ros_helpers.DOMAINS, no two ranges
share a domain, all lie in 0-232 (what Fast DDS accepts), and every domain number written in a
test or benchmark file lies in that file's own range (so two files can never meet on DDS)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from rbf_controller.ros.environment import DOMAIN_ID_MAX, TEST_DOMAINS
from ros_helpers import DOMAINS, check_domain, domains_of

REPO = Path(__file__).resolve().parents[1]
FILES = sorted([*(REPO / "test").glob("*.py"), *(REPO / "benchmarks").glob("*.py")])
STUDY = REPO / "rbf_controller" / "study" / "experiment.py"  # its --domain-base default has a row too
# Callables whose first positional argument is a ROS domain (NodeProcess: its second).
DOMAIN_ARGUMENT = {"ros_env": 0, "ros_environment": 0, "Probe": 0, "Watcher": 0, "bench_factory": 0,
                   "loop_factory": 0, "ControllerBench": 0, "Loop": 0, "NodeProcess": 1, "check_domain": 0}
# Nodes that take the domain from the environment they are started with (naive_timer_node: by
# realtime.py, in its domain; gc_pause, parameter_change: the shell's), so they write none.
FROM_ENVIRONMENT = {"naive_timer_node", "gc_pause", "parameter_change"}
# Files whose domains are refused before a participant is created (the refusal's own tests): they
# write out-of-range ids on purpose, and DDS never opens one.
REFUSED_BEFORE_DDS = {"test_domain_id"}
# What shows that a file talks to DDS (then it needs a row).
ROS_USES = {"Probe", "NodeProcess", "ros_env", "ros_environment", "run_trial", "ros_context", "domains_of"}


def _number(node) -> int | None:
    """The integer a literal node writes (an int, or a str of digits), else None."""
    if isinstance(node, ast.Constant):
        if isinstance(node.value, int) and not isinstance(node.value, bool):
            return node.value
        if isinstance(node.value, str) and node.value.isdigit():
            return int(node.value)
    return None


def _name(node) -> str:
    return node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""


def written_domains(source: str) -> list[tuple[int, int]]:
    """(line, domain) of every ROS domain written as a number in `source`."""
    found = []

    def note(node, value_node):
        value = _number(value_node)
        if value is not None:
            found.append((node.lineno, value))

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call):
            name = _name(node.func)
            if name in DOMAIN_ARGUMENT and len(node.args) > DOMAIN_ARGUMENT[name]:
                note(node, node.args[DOMAIN_ARGUMENT[name]])
            for keyword in node.keywords:
                if keyword.arg and ("domain" in keyword.arg.lower() or keyword.arg == "ROS_DOMAIN_ID"):
                    note(node, keyword.value)
            if name == "add_argument" and node.args and "domain" in str(getattr(node.args[0], "value", "")):
                for keyword in node.keywords:
                    if keyword.arg == "default":
                        note(node, keyword.value)
            if name == "parametrize" and len(node.args) >= 2 and isinstance(node.args[0], ast.Constant):
                names = [n.strip() for n in str(node.args[0].value).split(",")]
                if "domain" in names or "domain_id" in names:
                    index = names.index("domain" if "domain" in names else "domain_id")
                    for case in getattr(node.args[1], "elts", []):
                        if isinstance(case, ast.Tuple) and len(case.elts) > index:
                            note(node, case.elts[index])
        elif isinstance(node, ast.Assign):
            if any("domain" in _name(target).lower() for target in node.targets):
                note(node, node.value)
        elif isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == "ROS_DOMAIN_ID":
                    note(node, value)
        elif isinstance(node, (ast.List, ast.Tuple)):
            for before, after in zip(node.elts, node.elts[1:]):
                if isinstance(before, ast.Constant) and before.value in ("--domain-base", "--domain-id"):
                    note(node, after)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            arguments = node.args.args[len(node.args.args) - len(node.args.defaults):] + node.args.kwonlyargs
            defaults = node.args.defaults + [d for d in node.args.kw_defaults]
            for argument, default in zip(arguments, defaults):
                if default is not None and "domain" in argument.arg.lower():
                    note(node, default)
    return found


def uses_ros(source: str) -> bool:
    tree = ast.parse(source)
    return any(isinstance(node, ast.Call) and _name(node.func) in ROS_USES for node in ast.walk(tree)) or \
        "ROS_DOMAIN_ID" in source and "rclpy" in source or "rclpy.init(" in source


def test_the_table_gives_every_file_its_own_domains_within_0_to_232():
    owner = {}
    for name, row in DOMAINS.items():
        assert len(row) > 0 and row.step == 1, name
        assert 0 <= row.start and row.stop - 1 <= 232, f"{name}: {row} leaves 0-232"
        for domain in row:
            assert domain not in owner, f"ROS_DOMAIN_ID {domain} is in the rows of both {owner[domain]} and {name}"
            owner[domain] = name
        assert any(path.stem == name for path in [*FILES, STUDY]), f"DOMAINS has a row for {name}, which is no file"
    first, last = TEST_DOMAINS
    assert all(first <= row.start and row.stop - 1 <= last for row in DOMAINS.values()), \
        f"ros.environment.TEST_DOMAINS {TEST_DOMAINS}, which the refusal of a bad ROS_DOMAIN_ID quotes, must hold every row"


@pytest.mark.parametrize("path", [*FILES, STUDY], ids=lambda path: f"{path.parent.name}/{path.name}")
def test_every_domain_a_file_writes_is_in_its_own_row(path):
    if path.name in ("ros_helpers.py", "test_ros_domains.py"):
        return  # the table itself, and this file's own examples below
    if path.stem in REFUSED_BEFORE_DDS:
        return
    source = path.read_text()
    written = written_domains(source)
    if written or (uses_ros(source) and path.stem not in FROM_ENVIRONMENT):
        assert path.stem in DOMAINS, f"{path.name} uses ROS but has no row in ros_helpers.DOMAINS"
    for line, domain in written:
        assert domain in DOMAINS[path.stem], \
            f"{path.name}:{line}: ROS_DOMAIN_ID {domain} is outside its row {DOMAINS[path.stem]} of ros_helpers.DOMAINS"


def test_the_check_finds_domains_written_in_each_form():
    source = '''
env = {"ROS_DOMAIN_ID": "90"}
domain = 16
DOMAIN_ID = 60
probe = Probe(17)
node = NodeProcess("plant", 18, folder)
run_trial(study, trial, out, domain_id=37)
main(["--domain-base", "88"])
parser.add_argument("--domain-id", type=int, default=150)
def refusal(executable, domain_id=33): pass
@pytest.mark.parametrize("signum, domain", [(9, 5), (2, 6)])
def test(signum, domain): pass
env = dict(os.environ, ROS_DOMAIN_ID=str(80))
'''
    assert sorted(d for _, d in written_domains(source)) == sorted([90, 16, 60, 17, 18, 37, 88, 150, 33, 5, 6])
    assert not written_domains("domain = DOMAIN[0]\nprobe = Probe(DOMAIN[3])\nenv = ros_env(domains_of(__file__)[1])\n")


def test_a_domain_outside_the_table_is_refused_at_run_time():
    assert check_domain(domains_of(__file__.replace("test_ros_domains", "test_nodes"))[0]) in DOMAINS["test_nodes"]
    with pytest.raises(AssertionError, match="in no row"):
        check_domain(DOMAIN_ID_MAX + 1)
