"""The control core, the plant model and the offline study never import ROS."""

import ast
import subprocess
import sys

from conftest import REPO

PURE_MODULES = [
    "rbf_controller.core.kernels", "rbf_controller.core.estimator", "rbf_controller.core.control_law",
    "rbf_controller.core.model", "rbf_controller.core.trajectories", "rbf_controller.core.metrics",
    "rbf_controller.core.config", "rbf_controller.core.validation", "rbf_controller.core.params_file",
    "rbf_controller.core.trace",
    "sim_plant.joint", "rbf_controller.study.config", "rbf_controller.study.experiment",
    "rbf_controller.study.naming", "rbf_controller.study.results",
    # the offline bag tools and the report: they run where no ROS is installed
    "rbf_controller.bags.writer", "rbf_controller.bags.reader", "rbf_controller.study.metrics_cli",
    "rbf_controller.report.figures", "rbf_controller.report.document", "rbf_controller.report.tables",
    # the message formats and the decoders the nodes use, testable without ROS
    "rbf_controller.core.state_layout", "rbf_controller.wire.multiarray_cdr", "rbf_controller.wire.joint_state_cdr",
    "rbf_controller.core.inputs", "rbf_controller.core.velocity", "rbf_controller.wire.trajectory_cdr",
    "rbf_controller.nodes.reference_loader",
]
ROS_PACKAGES = ("rclpy", "rcl_interfaces", "sensor_msgs", "rosidl_parser", "rosbag2_py")


def test_importing_the_core_loads_no_rclpy():
    code = "import sys\n" + "".join(f"import {m}\n" for m in PURE_MODULES) + (
        f"ros = sorted(m for m in sys.modules if m.split('.')[0] in {ROS_PACKAGES!r})\n"
        "print(ros)\nsys.exit(1 if ros else 0)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_no_core_source_file_mentions_an_rclpy_import():
    for path in [*(REPO / "rbf_controller" / "core").glob("*.py"), REPO / "sim_plant" / "joint.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(name.split(".")[0] == "rclpy" for name in names), f"{path} imports rclpy"
