"""Configuration objects refuse bad values with a message naming parameter, value and range."""

import dataclasses

import numpy as np
import pytest

from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.validation import ConfigError
from sim_plant.joint import PlantConfig

from conftest import CONFIG


@pytest.mark.parametrize(
    "parameter, value, allowed",
    [
        ("lambda", 0.0, "[0.1, 10000]"), ("lambda", -30.0, "[0.1, 10000]"),
        ("eta", -0.1, "[0, 1e+06]"),
        ("mu", 0.0, "[0.001, 1e+06]"), ("mu", -5.0, "[0.001, 1e+06]"),
        ("neurons", 1, "integers [2, 1000]"), ("neurons", 0, "integers [2, 1000]"),
        ("gamma", 0.0, "[0.01, 100]"), ("gamma", -1.0, "[0.01, 100]"),
        ("pwm_limit", 0.0, "[0.01, 1]"), ("pwm_limit", 1.5, "[0.01, 1]"), ("pwm_limit", -0.5, "[0.01, 1]"),
        ("s_scale", 0.0, "[0.001, 1000]"), ("torque_per_pwm", -40.0, "[0.001, 10000]"),
        # Values at the edge of float64 that each made a NaN somewhere in the law.
        ("s_scale", 5e-324, "[0.001, 1000]"), ("gamma", 5e-324, "[0.01, 100]"),
        ("mu", 1e-310, "[0.001, 1e+06]"), ("eta", 1e308, "[0, 1e+06]"),
        ("nominal.mass", 1e308, "[0.001, 1000]"), ("nominal.com_distance", 1e308, "[0, 10]"),
        ("nominal.link_length", 1e308, "[0.001, 10]"), ("nominal.inertia", 1e308, "[0, 1000]"),
        ("max_position", 0.0, "[0.01, 1000]"), ("max_velocity", 1e308, "[0.01, 10000]"),
        # Positive but no joint's: they had been accepted (a controller that could never command,
        # a link of no mass). Each end of each range is physical.
        ("pwm_limit", 5e-324, "[0.01, 1]"), ("nominal.mass", 1e-300, "[0.001, 1000]"),
        ("lambda", 1e-300, "[0.1, 10000]"), ("torque_per_pwm", 1e-300, "[0.001, 10000]"),
        ("max_position", 1e-300, "[0.01, 1000]"), ("max_velocity", 5e-324, "[0.01, 10000]"),
        ("max_acceleration", 1e-300, "[0.1, 1e+06]"), ("nominal.link_length", 1e-300, "[0.001, 10]"),
        ("nominal.gravity", 1000.0, "[0, 20]"), ("nominal.payload_mass", 1e4, "[0, 1000]"),
        ("nominal.armature", 1e4, "[0, 100]"),
    ],
)
def test_out_of_range_values_are_refused_with_name_value_and_range(parameter, value, allowed):
    with pytest.raises(ConfigError) as refusal:
        ControllerConfig.from_parameters({parameter: value})
    message = str(refusal.value)
    assert message.startswith(f"{parameter} = {value:g}")
    assert allowed in message


def test_a_zero_model_inertia_is_refused_although_each_parameter_is_allowed_alone():
    with pytest.raises(ConfigError, match="model inertia m r² \\+ I \\+ m_p l² = 0 kg·m²; allowed: >= 1e-06"):
        ControllerConfig.from_parameters({"nominal.com_distance": 0.0, "nominal.inertia": 0.0})
    with pytest.raises(ConfigError, match="model inertia"):
        # the lightest link, its COM 10 µm off the axis: m r² = 1e-13 kg·m²
        ControllerConfig.from_parameters({"nominal.mass": 1e-3, "nominal.com_distance": 1e-5, "nominal.inertia": 0.0})
    ControllerConfig.from_parameters({"nominal.com_distance": 0.0})  # the inertia about the COM remains


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("parameter", ["lambda", "eta", "mu", "gamma", "pwm_limit", "nominal.mass"])
def test_non_finite_numbers_are_refused(parameter, value):
    with pytest.raises(ConfigError, match=f"{parameter} = .* is not finite"):
        ControllerConfig.from_parameters({parameter: value})


def test_unknown_kernel_is_refused_listing_the_valid_kernels():
    with pytest.raises(ConfigError, match="kernel = 'rbf' is not valid; allowed: gaussian, laplacian, imq, none"):
        ControllerConfig.from_parameters({"kernel": "rbf"})


def test_a_per_joint_list_must_have_one_entry_per_joint_and_each_entry_is_checked():
    with pytest.raises(ConfigError, match="lambda has 2 entries but there are 3 joints"):
        ControllerConfig(joints=("a", "b", "c"), lam=[1.0, 2.0])
    with pytest.raises(ConfigError, match=r"lambda\[1\] = -2 is out of range"):
        ControllerConfig(joints=("a", "b"), lam=[1.0, -2.0])


def test_misspelt_and_non_numeric_parameters_are_refused():
    with pytest.raises(ConfigError, match="unknown key.*lamda"):
        ControllerConfig.from_parameters({"lamda": 30.0})
    with pytest.raises(ConfigError, match="eta = 'fast' is not a number"):
        ControllerConfig.from_parameters({"eta": "fast"})
    with pytest.raises(ConfigError, match="is not a number"):
        ControllerConfig.from_parameters({"mu": True})


def test_a_refused_change_leaves_the_config_it_was_applied_to_as_it_was():
    config = ControllerConfig.from_parameters({"kernel": "imq", "lambda": 20.0})
    with pytest.raises(ConfigError):
        ControllerConfig.from_parameters({"lambda": -1.0}, base=config)
    assert config.lam == (20.0,) and config.kernel == "imq"


def test_shipped_controller_file_holds_the_study_settings():
    config = ControllerConfig.from_params_file(CONFIG / "controller.yaml")
    assert (config.lam, config.eta, config.mu, config.neurons) == ((30.0,), (10.0,), (100.0,), (6,))
    assert config.joints == ("shoulder_joint",) and config.rate_hz == 500.0
    # and the file round-trips through the ROS parameter names
    assert ControllerConfig.from_parameters(config.as_parameters()) == config


def test_plant_file_is_complete_and_refuses_bad_values():
    plant = PlantConfig.from_params_file(CONFIG / "plant.yaml")
    assert plant.mass == 5.0 and plant.sample_period == 0.002
    with pytest.raises(ConfigError, match="coulomb_friction = -1 is out of range"):
        dataclasses.replace(plant, coulomb_friction=-1.0)
    with pytest.raises(ConfigError, match="missing parameter.*mass"):
        PlantConfig.from_mapping({k: v for k, v in vars(plant).items() if k != "mass"})
    with pytest.raises(ConfigError, match="position_min"):
        dataclasses.replace(plant, position_min=1.0, position_max=0.5)


def test_a_changed_config_resets_scales_or_keeps_the_weights():
    from rbf_controller.core.config import build_controller, carried_weights

    old = ControllerConfig(joints=("a", "b"), mu=10.0)
    weights = np.array([[3.0, 4.0, 0, 0, 0, 0], [0.3, 0.4, 0, 0, 0, 0]])  # norms 5 and 0.5

    def carried(**change):
        new = dataclasses.replace(old, **change)
        return carried_weights(weights, old, new, build_controller([new]).estimator)

    assert not carried(kernel="imq").any() and carried(neurons=8).shape == (2, 8) and not carried(neurons=8).any()
    assert (carried(eta=1.0) == weights).all()  # any other change keeps them
    scaled = carried(mu=1.0)  # a smaller ball: the first joint's weights scaled just inside it
    assert np.linalg.norm(scaled[0]) == pytest.approx(1.0) and np.linalg.norm(scaled[0]) < 1.0
    assert (scaled[1] == weights[1]).all() and scaled[0] / np.linalg.norm(scaled[0]) == pytest.approx(weights[0] / 5.0)


def test_a_billion_laughs_config_file_is_refused_in_one_line_before_it_expands(tmp_path):
    """Every configuration file the package reads goes through core.params_file.read_yaml, which
    refuses YAML anchors and aliases as metadata.yaml's reader does (one helper): 600 bytes that
    would expand to 9^9 strings are refused by the parser's events, before anything is built."""
    from helpers import billion_laughs
    from rbf_controller.core.params_file import read_yaml
    from rbf_controller.study.config import StudyConfig
    from rbf_controller.tuning.space import SearchSpace
    from sim_plant.arm import ArmConfig

    laughs = billion_laughs(tmp_path / "laughs.yaml")
    params = billion_laughs(tmp_path / "params.yaml", "controller:\n  ros__parameters:\n", indent="    ")
    refusal = "YAML anchors and aliases are refused (they can expand a small file to gigabytes)"
    for load, path, named in [(lambda p: read_yaml(p, "parameter file"), laughs, "parameter file"),
                              (StudyConfig.from_file, laughs, "study file"),
                              (SearchSpace.from_file, laughs, "tuning file"),
                              (ControllerConfig.from_params_file, params, "parameter file"),
                              (ArmConfig.from_params_file, params, "parameter file")]:
        with pytest.raises(ConfigError) as refused:
            load(path)
        message = str(refused.value)
        column = 4 if path is laughs else 8
        assert message.startswith(f"{named} {path}: line {3 if path is params else 1}, column {column}: {refusal}"), message
        assert "\n" not in message


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIG.glob("*.yaml")))
def test_every_shipped_config_file_reads_as_plain_yaml_did(name):
    """The bounded, alias-free reader gives every file of config/ the document PyYAML's own
    safe_load gave."""
    import yaml

    from rbf_controller.core.params_file import read_yaml

    path = CONFIG / name
    assert read_yaml(path, "parameter file") == yaml.safe_load(path.read_text())


def test_the_shipped_config_files_still_build_their_configs():
    from rbf_controller.study.config import StudyConfig
    from rbf_controller.tuning.space import SearchSpace
    from sim_plant.arm import ArmConfig

    assert ControllerConfig.from_params_file(CONFIG / "controller.yaml").joints == ("shoulder_joint",)
    assert ControllerConfig.from_params_file(CONFIG / "qarm4.yaml").model == "urdf"
    assert PlantConfig.from_params_file(CONFIG / "plant.yaml").torque_per_pwm > 0
    assert len(ArmConfig.from_params_file(CONFIG / "qarm4.yaml").joint_names) == 4
    for study in ("study.yaml", "study_qarm4.yaml"):
        assert StudyConfig.from_file(CONFIG / study).trials()
    assert SearchSpace.from_file(CONFIG / "tune.yaml").variables
