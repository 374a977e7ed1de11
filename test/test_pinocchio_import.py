"""Pinocchio is imported only for `model: urdf`: the single-link nodes start without it.

Each case runs in a fresh interpreter and looks at `sys.modules`.
"""

import subprocess
import sys

import pytest

# The node modules behind the console scripts that a single-link run starts.
SINGLE_LINK_NODE_MODULES = ("rbf_controller.nodes.controller", "sim_plant.plant_node", "rbf_controller.nodes.reference",
                            "rbf_controller.nodes.recorder", "rbf_controller.study.experiment")


def _loads_pinocchio(code: str) -> bool:
    program = f"import sys\n{code}\nprint('pinocchio' in sys.modules)\n"
    result = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.parametrize("module", SINGLE_LINK_NODE_MODULES)
def test_importing_a_single_link_node_does_not_import_pinocchio(module):
    pytest.importorskip("rclpy")
    assert not _loads_pinocchio(f"import {module}")


def test_a_single_link_controller_is_built_without_pinocchio_and_a_urdf_one_with_it():
    build = "from rbf_controller.core.config import ControllerConfig, build_controller\n"
    assert not _loads_pinocchio(build + "build_controller([ControllerConfig()])")
    arm = "ControllerConfig(model='urdf', joints=('shoulder_joint', 'arm_joint'))"
    assert _loads_pinocchio(build + f"build_controller([{arm}])")
