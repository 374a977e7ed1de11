"""The control core, the plant model and the offline study never import ROS."""

import ast
import subprocess
import sys

from conftest import REPO

# The subpackages that never import ROS: the math, the wire formats, the bag tools, the study, the
# report and the scoring of bags (they run where no ROS is installed), and the nodes' plain parts.
PURE_PACKAGES = ("core", "wire", "bags", "study", "report", "scoring")
PURE_MODULES = sorted(
    f"rbf_controller.{path.parent.name}.{path.stem}"
    for package in PURE_PACKAGES for path in (REPO / "rbf_controller" / package).glob("*.py")
    if path.stem != "__init__"
) + ["sim_plant.joint", "sim_plant.arm", "rbf_controller.nodes.reference_loader", "rbf_controller.nodes.state_batch",
     "rbf_controller.nodes.watchdog", "rbf_controller.nodes.reference_clock"]
ROS_PACKAGES = ("rclpy", "rcl_interfaces", "sensor_msgs", "rosidl_parser", "rosbag2_py")


def test_importing_the_core_loads_no_rclpy():
    code = "import sys\n" + "".join(f"import {m}\n" for m in PURE_MODULES) + (
        f"ros = sorted(m for m in sys.modules if m.split('.')[0] in {ROS_PACKAGES!r})\n"
        "print(ros)\nsys.exit(1 if ros else 0)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_no_core_source_file_mentions_an_rclpy_import():
    for path in [*(REPO / "rbf_controller" / "core").glob("*.py"), REPO / "sim_plant" / "joint.py",
                 REPO / "sim_plant" / "arm.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(name.split(".")[0] == "rclpy" for name in names), f"{path} imports rclpy"
