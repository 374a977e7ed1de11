"""Shared test set-up.

Every ROS process a test starts must keep DDS discovery on loopback; the node tests also give
each test its own ROS_DOMAIN_ID. Setting the variable here covers processes started by tests.
"""

import os
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"


def _rosbag2_fixtures() -> Path:
    """Real rosbag2 bags, in shared/ beside the checkout (as CI lays it) or this workplace's."""
    for candidate in (REPO.parent / "shared" / "fixtures" / "rosbag2", Path("/work/shared/fixtures/rosbag2")):
        if candidate.is_dir():
            return candidate
    # Not a skip: the tests that read them must fail loudly when the fixtures are missing.
    return REPO.parent / "shared" / "fixtures" / "rosbag2"


FIXTURES = _rosbag2_fixtures()


@pytest.fixture
def plant_config():
    from sim_plant.joint import PlantConfig

    return PlantConfig.from_params_file(CONFIG / "plant.yaml")


@pytest.fixture
def ideal_plant_config(plant_config):
    """The study's joint with nothing the nominal model lacks: no friction, exact sensors."""
    import dataclasses

    return dataclasses.replace(
        plant_config, viscous_friction=0.0, coulomb_friction=0.0, encoder_counts_per_rev=0,
        position_noise_std=0.0, velocity_noise_std=0.0, substeps=20,
        position_min=-3.0, position_max=3.0,
    )
