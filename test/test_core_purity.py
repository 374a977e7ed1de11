"""The control core, the plant model and the offline study never import ROS; core/ and report/
import nothing from the layers above them."""

import ast
import subprocess
import sys

from conftest import REPO

# The subpackages that never import ROS: the math, the wire formats, the bag tools, the study, the
# report and the scoring of bags (they run where no ROS is installed), the QArm's board session and
# safety rules (the driver's and the hardware-clocked loop's), and the nodes' plain parts.
PURE_PACKAGES = ("core", "wire", "bags", "study", "report", "scoring", "hardware")
PURE_MODULES = sorted(
    f"rbf_controller.{path.parent.name}.{path.stem}"
    for package in PURE_PACKAGES for path in (REPO / "rbf_controller" / package).glob("*.py")
    if path.stem != "__init__"
) + ["sim_plant.joint", "sim_plant.arm", "sim_plant.hil_api", "sim_plant.hil_emulator",
     "sim_plant.hil_emulator.backing", "rbf_controller.nodes.reference_loader", "rbf_controller.nodes.state_batch",
     "rbf_controller.nodes.watchdog", "rbf_controller.nodes.reference_clock", "rbf_controller.nodes.control_loop",
     "rbf_controller.nodes.hil_loop"]
ROS_PACKAGES = ("rclpy", "rcl_interfaces", "sensor_msgs", "rosidl_parser", "rosbag2_py")


def test_importing_the_core_loads_no_rclpy():
    code = "import sys\n" + "".join(f"import {m}\n" for m in PURE_MODULES) + (
        f"ros = sorted(m for m in sys.modules if m.split('.')[0] in {ROS_PACKAGES!r})\n"
        "print(ros)\nsys.exit(1 if ros else 0)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_no_core_source_file_mentions_an_rclpy_import():
    for path in [*(REPO / "rbf_controller" / "core").glob("*.py"), REPO / "sim_plant" / "joint.py",
                 REPO / "sim_plant" / "arm.py", REPO / "sim_plant" / "hil_api.py",
                 *(REPO / "sim_plant" / "hil_emulator").glob("*.py"),
                 *(REPO / "rbf_controller" / "hardware").glob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(name.split(".")[0] == "rclpy" for name in names), f"{path} imports rclpy"


# The layers below may not import the layers above: `core/` is the bottom, `report/` draws and
# tabulates what `study/` and `tuning/` hand it as plain traces, metrics and arrays. An import
# upward (e.g. report → study, as `study.naming` once was) makes a circle, since study and tuning
# import report. `paths` (where the installed package's files are; it imports nothing of ours) is
# below every layer.
ALLOWED_IMPORTS = {
    "core": {"core", "paths"},
    "report": {"core", "report", "paths"},
}


def _rbf_controller_imports(path):
    """The rbf_controller subpackages `path` imports anywhere in it (also inside functions)."""
    imported = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (the check reads absolute names)"
            names = [node.module or ""]
            if node.module == "rbf_controller":
                names = [f"rbf_controller.{alias.name}" for alias in node.names]
        else:
            continue
        imported.update(name.split(".")[1] for name in names
                        if name.startswith("rbf_controller.") and len(name.split(".")) > 1)
    return imported


def test_core_and_report_import_nothing_from_the_layers_above_them():
    for package, allowed in ALLOWED_IMPORTS.items():
        files = sorted((REPO / "rbf_controller" / package).glob("*.py"))
        assert files, package
        for path in files:
            upward = _rbf_controller_imports(path) - allowed
            assert not upward, f"{path.relative_to(REPO)} imports rbf_controller.{sorted(upward)}"
