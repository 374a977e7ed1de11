"""The simulated joint has what makes d non-zero on real hardware (see doc/method.md)."""

import dataclasses
import math

import numpy as np
import pytest

from sim_plant.joint import JointState, SimulatedJoint


def _hold(plant, pwm, seconds, state=None):
    state = state or plant.initial_state()
    for _ in range(int(round(seconds / plant.config.sample_period))):
        state = plant.step(state, np.full(plant.lanes, pwm))
    return state


def test_gravity_pulls_the_link_away_from_upright(plant_config):
    plant = SimulatedJoint(plant_config)
    # from 0.2 rad gravity (17.2 N·m · sin 0.2 = 3.4 N·m) overcomes Coulomb friction (1 N·m)
    state = _hold(plant, 0.0, 0.3, JointState(np.array([0.2]), np.zeros(1)))
    assert state.position[0] > 0.3 and state.velocity[0] > 0.0
    mirrored = _hold(plant, 0.0, 0.3, JointState(np.array([-0.2]), np.zeros(1)))
    assert mirrored.position[0] == pytest.approx(-state.position[0])


def test_coulomb_friction_holds_a_torque_below_it(plant_config):
    plant = SimulatedJoint(plant_config)  # at upright, gravity is zero: only friction resists
    pwm = 0.5 * plant_config.coulomb_friction / plant_config.torque_per_pwm
    state = _hold(plant, pwm, 1.0)
    # the smoothed friction lets the joint creep, but slower than its smoothing velocity
    assert abs(state.velocity[0]) < plant_config.friction_smoothing_velocity
    assert abs(state.position[0]) < 0.01


def test_viscous_friction_sets_the_terminal_speed(plant_config):
    config = dataclasses.replace(plant_config, gravity=0.0, position_min=-1e3, position_max=1e3)
    pwm = 0.05
    state = _hold(SimulatedJoint(config), pwm, 12.0)  # time constant M / b = 1.3 s
    expected = (pwm * config.torque_per_pwm - config.coulomb_friction) / config.viscous_friction
    assert state.velocity[0] == pytest.approx(expected, rel=1e-3)


def test_actuator_saturates_at_full_duty_and_ignores_nan(plant_config):
    plant = SimulatedJoint(plant_config)
    np.testing.assert_array_equal(plant.motor_torque(np.array([5.0, -3.0, np.nan, 0.5])),
                                  [40.0, -40.0, 0.0, 20.0])


def test_the_joint_stops_at_its_limits(plant_config):
    plant = SimulatedJoint(plant_config)
    state = _hold(plant, 1.0, 3.0)
    assert state.position[0] == plant_config.position_max and state.velocity[0] == 0.0
    state = _hold(plant, -1.0, 6.0, state)
    assert state.position[0] == plant_config.position_min


@pytest.mark.parametrize("lanes", [1, 3])
def test_the_applied_torque_is_part_of_the_state(plant_config, lanes):
    plant = SimulatedJoint(plant_config, lanes=lanes)
    assert plant.measure(plant.initial_state()).effort.tolist() == [0.0] * lanes
    state = plant.step(plant.initial_state(), np.full(lanes, 0.25))
    assert state.torque.tolist() == [0.25 * plant_config.torque_per_pwm] * lanes
    # the effort depends on the state alone: another plant, or an older state, measures its own
    assert SimulatedJoint(plant_config, lanes=lanes).measure(state).effort.tolist() == state.torque.tolist()
    plant.step(state, np.full(lanes, -1.0))
    assert plant.measure(state).effort.tolist() == state.torque.tolist()
    assert plant.measure(JointState(np.zeros(lanes), np.zeros(lanes))).effort.tolist() == [0.0] * lanes


def test_position_is_quantised_to_the_encoder_resolution(plant_config):
    plant = SimulatedJoint(plant_config)
    resolution = 2.0 * math.pi / plant_config.encoder_counts_per_rev
    measured = plant.measure(JointState(np.array([0.123456789]), np.zeros(1))).position[0]
    assert measured / resolution == pytest.approx(round(measured / resolution), abs=1e-9)
    assert abs(measured - 0.123456789) <= resolution / 2


def test_noise_is_seeded_so_runs_repeat(plant_config):
    noisy = dataclasses.replace(plant_config, position_noise_std=0.001, velocity_noise_std=0.01,
                                encoder_counts_per_rev=0)
    state = JointState(np.zeros(1), np.zeros(1))
    first = [SimulatedJoint(noisy).measure(state) for _ in range(1)]
    runs = []
    for seed in (7, 7, 8):
        plant = SimulatedJoint(dataclasses.replace(noisy, noise_seed=seed))
        runs.append(np.array([plant.measure(state)[:2] for _ in range(100)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    assert 0.0005 < runs[0][:, 0].std() < 0.002 and first[0].position[0] != 0.0


def test_internal_substeps_converge(plant_config):
    def trajectory(substeps):
        plant = SimulatedJoint(dataclasses.replace(plant_config, substeps=substeps, gravity=0.0,
                                                   position_min=-1e3, position_max=1e3))
        state, positions = JointState(np.array([0.3]), np.zeros(1)), []
        for k in range(500):
            state = plant.step(state, np.array([0.1 * math.sin(k * 0.02)]))
            positions.append(state.position[0])
        return np.array(positions)

    fine = trajectory(256)
    error = {n: np.max(np.abs(trajectory(n) - fine)) for n in (1, 4, 16)}
    # semi-implicit Euler is first order: four times the substeps, a quarter of the error
    assert error[4] < 0.3 * error[1] and error[16] < 0.3 * error[4]
    assert error[4] < 5e-4  # rad, with the default 4 substeps: well below one encoder count


def test_copies_of_the_joint_do_not_interact(plant_config):
    bank = SimulatedJoint(plant_config, lanes=3)
    single = SimulatedJoint(plant_config)
    bank_state, single_state = bank.initial_state(), single.initial_state()
    for k in range(200):
        bank_state = bank.step(bank_state, np.array([0.2, -0.4, 0.9]))
        single_state = single.step(single_state, np.array([-0.4]))
    assert bank_state.position[1] == single_state.position[0]


def test_one_lane_is_bit_identical_to_a_lane_of_the_vectorised_joint(plant_config):
    # The plant node simulates one lane, the offline study twelve at once: their equality is
    # what makes node runs reproduce the offline tables. Random duty cycles beyond saturation,
    # NaN, and long pushes into both stops exercise every branch.
    rng = np.random.default_rng(7)
    pwm = rng.uniform(-1.5, 1.5, 6000)
    pwm[1000:1800], pwm[3000:3800] = 1.0, -1.0  # drive into the upper, then the lower stop
    pwm[rng.integers(0, pwm.size, 20)] = math.nan
    single, bank = SimulatedJoint(plant_config), SimulatedJoint(plant_config, lanes=4)
    single_state, bank_state = single.initial_state(), bank.initial_state()
    positions = []
    for duty in pwm:
        single_state = single.step(single_state, np.array([duty]))
        bank_state = bank.step(bank_state, np.array([0.3, duty, -0.7, 1.0]))
        assert single_state.position[0] == bank_state.position[1]
        assert single_state.velocity[0] == bank_state.velocity[1]
        positions.append(single_state.position[0])
    assert max(positions) == plant_config.position_max and min(positions) == plant_config.position_min
    measured_single, measured_bank = single.measure(single_state), bank.measure(bank_state)
    assert measured_single.effort[0] == measured_bank.effort[1]


def test_sim_plant_depends_only_on_the_core_the_wire_formats_ros_and_paths():
    import ast
    from pathlib import Path

    import sim_plant

    allowed = ("rbf_controller.core", "rbf_controller.wire", "rbf_controller.ros", "rbf_controller.paths")
    imported = []
    for path in sorted(Path(sim_plant.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                imported.append((path.name, node.module))
            elif isinstance(node, ast.Import):
                imported += [(path.name, alias.name) for alias in node.names]
    outside = [(name, module) for name, module in imported
               if module.split(".")[0] == "rbf_controller" and not module.startswith(allowed)]
    assert not outside, f"sim_plant imports beyond {allowed}: {outside}"


def test_the_plant_nodes_options_are_checked_against_the_joint(plant_config):
    from rbf_controller.core.validation import ConfigError
    from sim_plant.plant_node import OPTION_PARAMETERS, PlantOptions

    defaults = {param.name: param.default for param in OPTION_PARAMETERS}
    build = PlantOptions.for_joint(plant_config)
    options = build({**defaults, "command_timeout": 1}, None)
    assert options.command_timeout == 1.0 and isinstance(options.command_timeout, float)
    assert all(param.read_only for param in OPTION_PARAMETERS)
    with pytest.raises(ConfigError, match=r"command_timeout = 0.002 is out of range; allowed: \(0.002, 10\]"):
        build({**defaults, "command_timeout": plant_config.sample_period}, None)
    with pytest.raises(ConfigError, match="cannot run lock-step"):
        build({**defaults, "lockstep": True, "state_reliability": "best_effort"}, None)
    with pytest.raises(ConfigError, match="joint_name 'shoulder_joint' is not in command_joints"):
        build({**defaults, "command_joints": ["arm_joint"]}, None)
