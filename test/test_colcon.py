"""The package as a ROS 2 user gets it: `colcon build`, then the installed executables.

One colcon build of a copy of the package (package.xml, setup.py, setup.cfg, resource/, config/,
urdf/, rbf_controller/, sim_plant/) in a temporary workspace, shared by every test of this file. The
build uses the colcon of the Python environment running the tests (the venv's, so the installed
scripts run that Python 3.12 with its rclpy wheels). The tests then check the install layout that
`ros2 run rbf_controller <exe>` and `ros2 pkg` rely on, that the installed code is the code that
runs (the venv also holds an editable install of the source tree, which must not be picked up
once the workspace is sourced), and that the installed `controller` runs, talks over DDS
(diagnostics, in this file's ROS domain from ros_helpers.DOMAINS, discovery on this machine) and exits with 0 on SIGINT.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ros_helpers import domains_of

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "rbf_controller"
PACKAGE_SOURCES = ["package.xml", "setup.py", "setup.cfg", "resource", "config", "urdf", "rbf_controller", "sim_plant"]
EXECUTABLES = ["controller", "plant", "qarm_driver", "reference", "recorder", "metrics", "experiment"]
VENV_BIN = Path(sys.executable).parent
COLCON = VENV_BIN / "colcon"
DOMAIN_ID = domains_of(__file__)[0]
BUILD_TIMEOUT = 600.0  # [s]
NODE_TIMEOUT = 30.0  # [s] for the controller to start and publish; it takes a few seconds


def _environment(**extra) -> dict:
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(VENV_BIN), env.get("PATH", "")])
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
    # The workspace's own setup decides what is importable, as in a fresh shell.
    env.pop("PYTHONPATH", None)
    env.pop("AMENT_PREFIX_PATH", None)
    env.pop("COLCON_PREFIX_PATH", None)
    env.update(extra)
    return env


def _sourced(workspace: Path, command: str) -> list[str]:
    """bash running `command` after `source install/setup.bash`, as a user's shell would."""
    return ["bash", "-c", f"source {shlex.quote(str(workspace / 'install' / 'setup.bash'))} && {command}"]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("colcon_ws")
    destination = root / "src" / PACKAGE
    destination.mkdir(parents=True)
    for name in PACKAGE_SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, destination / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(source, destination / name)
    result = subprocess.run([str(COLCON), "build", "--base-paths", "src"], cwd=root, env=_environment(),
                            capture_output=True, text=True, timeout=BUILD_TIMEOUT)
    (root / "colcon_build.log").write_text(result.stdout + "\n--- stderr ---\n" + result.stderr)
    assert result.returncode == 0, f"colcon build failed ({result.returncode}):\n{result.stdout}\n{result.stderr}"
    return root


@pytest.fixture(scope="module")
def prefix(workspace) -> Path:
    return workspace / "install" / PACKAGE


def test_colcon_build_succeeds(workspace):
    log = (workspace / "colcon_build.log").read_text()
    assert "1 package finished" in log, log
    assert (workspace / "install" / "setup.bash").is_file()


def test_executables_are_where_ros2_run_looks(prefix):
    lib = prefix / "lib" / PACKAGE
    for name in EXECUTABLES:
        path = lib / name
        assert path.is_file(), f"{path} missing"
        assert os.access(path, os.X_OK), f"{path} is not executable"
        shebang = path.read_text().splitlines()[0]
        assert shebang.startswith("#!"), shebang
        interpreter = Path(shebang[2:].strip())
        # the Python colcon ran with: the venv's 3.12, which has the rclpy wheels
        assert interpreter.parent == VENV_BIN, shebang
        assert interpreter.name.startswith("python"), shebang


def test_share_files_and_resource_index_installed(prefix):
    share = prefix / "share" / PACKAGE
    shipped = sorted(p.name for p in (REPO / "config").iterdir() if p.suffix in (".yaml", ".xml"))
    assert shipped and "fastdds_discovery.xml" in shipped, "no config/*.yaml, *.xml in the source tree"
    installed = sorted(p.name for p in (share / "config").iterdir() if p.suffix in (".yaml", ".xml"))
    assert installed == shipped
    for name in shipped:
        assert (share / "config" / name).read_bytes() == (REPO / "config" / name).read_bytes()
    assert (share / "package.xml").read_bytes() == (REPO / "package.xml").read_bytes()
    for urdf in (REPO / "urdf").glob("*.urdf"):
        assert (share / "urdf" / urdf.name).read_bytes() == urdf.read_bytes(), f"urdf/{urdf.name} not installed"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()


def test_sourced_workspace_imports_the_installed_copy(workspace, prefix):
    """With the workspace sourced, the installed scripts' Python imports the installed package
    (not the editable source tree of the venv), and finds the installed config files.

    Run from the workspace root, as a user would: `python -c` puts the working directory first on
    sys.path, so run from the source tree it would import the source tree's copy."""
    controller = prefix / "lib" / PACKAGE / "controller"
    interpreter = controller.read_text().splitlines()[0][2:].strip()
    probe = (
        "import json, sys, importlib.metadata as md\n"
        "import rbf_controller, rbf_controller.nodes.controller as c, sim_plant.plant_node as p\n"
        "import sim_plant.hil_emulator as h\n"
        "from rbf_controller.paths import config_dir, urdf_file\n"
        "print(json.dumps({'package': rbf_controller.__file__, 'controller': c.__file__, 'plant': p.__file__,\n"
        "    'hil_emulator': h.__file__,\n"
        "    'config': str(config_dir()), 'urdf': str(urdf_file('qarm.urdf')),\n"
        "    'dist': str(md.distribution('rbf-controller')._path),\n"
        "    'version': list(sys.version_info[:2])}))\n"
    )
    result = subprocess.run(_sourced(workspace, f"exec {shlex.quote(interpreter)} -c {shlex.quote(probe)}"),
                            cwd=workspace, env=_environment(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout.strip().splitlines()[-1])
    site_packages = prefix / "lib" / "python3.12" / "site-packages"
    assert found["version"] == [3, 12]
    for key in ("package", "controller", "plant", "hil_emulator", "dist"):
        assert Path(found[key]).resolve().is_relative_to(site_packages.resolve()), (key, found[key])
    assert Path(found["config"]).resolve() == (prefix / "share" / PACKAGE / "config").resolve()
    assert Path(found["urdf"]).resolve() == (prefix / "share" / PACKAGE / "urdf" / "qarm.urdf").resolve()


def test_installed_controller_runs_publishes_diagnostics_and_stops_on_sigint(workspace, prefix, tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    controller = prefix / "lib" / PACKAGE / "controller"
    stderr_path = tmp_path / "controller.stderr"
    # PYTHONVERBOSE makes the controller's Python name the file behind every import it does.
    command = f"PYTHONVERBOSE=1 exec {shlex.quote(str(controller))} --ros-args -p kernel:=laplacian"
    with open(stderr_path, "w") as stderr, open(tmp_path / "controller.stdout", "w") as stdout:
        process = subprocess.Popen(_sourced(workspace, command), cwd=workspace, env=_environment(),
                                   stdout=stdout, stderr=stderr)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    seen = []
    try:
        node = rclpy.create_node("colcon_test_monitor", context=context)
        node.create_subscription(DiagnosticArray, "/diagnostics", seen.append, 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + NODE_TIMEOUT
        status = None
        while status is None and time.monotonic() < deadline and process.poll() is None:
            executor.spin_once(timeout_sec=0.1)
            for message in seen:
                for candidate in message.status:
                    values = {kv.key: kv.value for kv in candidate.values}
                    if "kernel" in values:
                        status = (candidate, values)
        assert process.poll() is None, f"controller exited early ({process.returncode}):\n{stderr_path.read_text()[-3000:]}"
        assert status is not None, f"no controller diagnostics within {NODE_TIMEOUT:g} s"
        candidate, values = status
        assert values["kernel"] == "laplacian"
        assert "controller" in candidate.name
        executor.remove_node(node)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            code = process.wait(20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            code = None
    log = stderr_path.read_text()
    assert code == 0, f"exit code {code} after SIGINT:\n{log[-3000:]}"
    assert "with kernel laplacian" in log
    assert "stopping:" in log  # the runner's clean shutdown ran

    # Every module of the package that the running controller imported came from the install.
    loaded = re.findall(r"^# code object from '?([^'\n]+?)'?$", log, flags=re.MULTILINE)
    ours = [Path(p) for p in loaded if "/rbf_controller/" in p or "/sim_plant/" in p]
    assert any(p.name.startswith("controller.") and p.parent.name == "nodes" for p in ours), \
        "nodes/controller.py import not seen"
    site_packages = (prefix / "lib" / "python3.12" / "site-packages").resolve()
    outside = [str(p) for p in ours if not p.resolve().is_relative_to(site_packages)]
    assert not outside, f"modules imported from outside the install: {outside}"
