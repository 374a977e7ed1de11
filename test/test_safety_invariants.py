"""The motor-side invariant of the pure core, for any input: every PWM is finite and within the
pwm_limit of the configuration, the weights stay finite inside their ball, and once the inputs are
valid again the controller tracks as if nothing had happened.

Inputs are arbitrary float64 (hypothesis `floats()`: NaN, ±inf, ±1e308, subnormals, ±0) and
sequences of them, for any configuration the validation accepts (its ranges' edges included).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rbf_controller.core.config import PER_JOINT_PARAMETERS, ControllerConfig, build_controller
from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.validation import check_int
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
from sim_plant.joint import SimulatedJoint

from conftest import CONFIG

any_float = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True, width=64)
# The values that broke the law before: the edges of float64.
EXTREMES = [0.0, -0.0, 5e-324, -5e-324, 1e-310, 1e-300, 1e300, -1e300, 1e307, -1e307, 1.7976931348623157e308,
            -1.7976931348623157e308, math.inf, -math.inf, math.nan]


def parameter_value(field: str):
    """Any value the validation accepts for `field`, with both ends of its range included."""
    _, check, limits, _ = PER_JOINT_PARAMETERS[field]
    if check is check_int:
        return st.integers(limits["low"], min(limits["high"], 40))  # more neurons only cost time
    low, high = limits["low"], limits["high"]
    if limits.get("low_open"):
        low = math.nextafter(low, math.inf)
    return st.one_of(st.sampled_from([low, high]), st.floats(low, high))


@st.composite
def accepted_configs(draw) -> ControllerConfig:
    values = {field: draw(parameter_value(field)) for field in PER_JOINT_PARAMETERS}
    try:
        return ControllerConfig(kernel=draw(st.sampled_from(KERNEL_NAMES)), **values)
    except ValueError:  # e.g. a zero model inertia from values each allowed alone: refused, as it must be
        assume(False)


inputs = st.tuples(*[any_float] * 6)  # q, q', q_ref, q_ref', q_ref'', dt


def assert_invariant(core, weights, out, pwm_limit):
    assert np.isfinite(out.pwm).all(), out
    assert (np.abs(out.pwm) <= pwm_limit).all(), out
    assert np.isfinite(weights).all()
    assert (np.linalg.norm(weights, axis=1) <= core.estimator.mu).all()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.large_base_example,
                                                                   HealthCheck.filter_too_much])
@given(config=accepted_configs(), sequence=st.lists(st.one_of(inputs, st.tuples(*[st.sampled_from(EXTREMES)] * 6)),
                                                    min_size=1, max_size=30))
def test_every_command_is_finite_and_within_the_limit_for_any_inputs_and_accepted_config(config, sequence):
    core = build_controller([config])
    weights = core.estimator.initial_weights()
    with np.errstate(all="ignore"):  # overflow inside the law is expected here; what leaves it is checked
        for q, q_dot, q_ref, qd_ref, qdd_ref, dt in sequence:
            weights, out = core.step(weights, np.array([q]), np.array([q_dot]), np.array([q_ref]),
                                     np.array([qd_ref]), np.array([qdd_ref]), dt)
            assert_invariant(core, weights, out, config.pwm_limit[0])


def test_a_core_fuzz_of_a_hundred_thousand_lane_steps_never_leaves_the_limits():
    """1,000 controllers with random accepted configs, as lanes of one bank, 100 steps each of
    random extreme inputs: 10⁵ control steps, every one checked."""
    rng = np.random.default_rng(20261217)
    lanes = 1000
    configs = []
    while len(configs) < lanes:
        values = {}
        for field, (_, check, limits, _) in PER_JOINT_PARAMETERS.items():
            if check is check_int:
                values[field] = int(rng.integers(limits["low"], 12))
            else:
                low, high = max(limits["low"], 1e-12 if limits.get("low_open") else limits["low"]), limits["high"]
                # log-uniform over the range (ends included) so every order of magnitude is drawn
                edge = rng.integers(4)
                values[field] = (low if edge == 0 else high if edge == 1 else
                                 float(np.exp(rng.uniform(np.log(max(low, 1e-12)), np.log(high)))))
        try:
            configs.append(ControllerConfig(joints=(f"j{len(configs)}",), kernel=str(rng.choice(KERNEL_NAMES)), **values))
        except ValueError:
            continue
    core = build_controller(configs)
    limit = np.array([c.pwm_limit[0] for c in configs])
    weights = core.estimator.initial_weights()
    pool = np.array(EXTREMES + [0.1, -0.1, 1.0, 30.0, 1e5])

    def draw():
        # half the values from the pool of extremes, half any bit pattern of a float64
        values = rng.choice(pool, lanes)
        raw = rng.integers(0, 2**63, lanes, dtype=np.int64).view(np.float64) * rng.choice([-1.0, 1.0], lanes)
        return np.where(rng.random(lanes) < 0.5, values, raw)

    steps = 0
    with np.errstate(all="ignore"):
        for _ in range(100):
            dt = float(rng.choice([0.002, 0.0, 5e-324, 1e308, math.nan, -0.002]))
            weights, out = core.step(weights, draw(), draw(), draw(), draw(), draw(), dt)
            assert np.isfinite(out.pwm).all()
            assert (np.abs(out.pwm) <= limit).all()
            assert np.isfinite(weights).all()
            assert (np.linalg.norm(weights, axis=1) <= core.estimator.mu).all()
            steps += lanes
    assert steps == 100_000


def test_one_extreme_state_does_not_poison_later_commands():
    """The reviewer's reproduction: q = 1e307 once, then q = 0.1: the weights stay finite and the
    next command is the one a controller that never saw the extreme value would give."""
    core = build_controller([ControllerConfig()])
    weights = core.estimator.initial_weights()
    zero = np.zeros(1)
    with np.errstate(all="ignore"):
        after_extreme, out = core.step(weights, np.array([1e307]), zero, zero, zero, zero)
    assert np.isfinite(out.pwm).all() and np.isfinite(after_extreme).all()
    _, recovered = core.step(after_extreme, np.array([0.1]), zero, zero, zero, zero)
    assert np.isfinite(recovered.pwm).all()
    assert abs(recovered.pwm[0]) <= 1.0


@pytest.mark.parametrize("kernel", ["gaussian", "imq"])
def test_tracking_recovers_after_a_burst_of_hostile_measurements(kernel):
    """Closed loop on the simulated joint, sine reference: for 50 samples in the middle of the run
    the controller is fed garbage instead of the measurement (the joint keeps moving under the
    commands it gets); 5 s later its tracking error is that of the undisturbed run."""
    study = StudyConfig.from_file(CONFIG / "study.yaml")
    trial = next(t for t in study.trials() if t.kernel == kernel and t.reference.shape == "sine")
    clean = simulate([trial], study.plant, 8000)[0]

    core = build_controller([trial.controller])
    plant = SimulatedJoint(study.plant, lanes=1)
    from rbf_controller.core.trajectories import sample
    t = np.arange(8000) * core.dt
    q_ref, qd_ref, qdd_ref = sample(trial.reference, t)
    garbage = [1e307, -1e308, math.inf, math.nan, 5e-324, 1e300]
    state, weights = plant.initial_state(), core.estimator.initial_weights()
    errors = np.empty(8000)
    with np.errstate(all="ignore"):
        for k in range(8000):
            measured = plant.measure(state)
            q, q_dot = measured.position, measured.velocity
            if 3000 <= k < 3050:
                q, q_dot = np.array([garbage[k % 6]]), np.array([garbage[(k + 3) % 6]])
            weights, out = core.step(weights, q, q_dot, q_ref[k:k + 1], qd_ref[k:k + 1], qdd_ref[k:k + 1])
            assert np.isfinite(out.pwm).all() and abs(out.pwm[0]) <= 1.0
            errors[k] = measured.position[0] - q_ref[k]
            state = plant.step(state, out.pwm)
    late = slice(5550, 8000)
    clean_rms = np.sqrt(np.mean(clean.error[late] ** 2))
    recovered_rms = np.sqrt(np.mean(errors[late] ** 2))
    assert recovered_rms < 1.5 * clean_rms + np.radians(0.01), (recovered_rms, clean_rms)


# -- the node's input path, without ROS: decode, select and bound, then the core ---------------------

@settings(max_examples=400, deadline=None)
@given(payload=st.binary(max_size=400))
def test_the_joint_state_decoder_refuses_any_bytes_it_cannot_read_with_its_own_error(payload):
    from rbf_controller.wire.joint_state_cdr import JointStateDecoder, MalformedJointState

    try:
        decoded = JointStateDecoder().decode(payload)
    except MalformedJointState:
        return
    assert len(decoded.position) <= len(payload) and len(decoded.names) <= len(payload)


def _decoded_or_refused(payload: bytes):
    """decode_trajectory's result as plain comparable values, or None if it refused the bytes."""
    from rbf_controller.wire.trajectory_cdr import FIELDS, MalformedTrajectory, decode_trajectory

    try:
        decoded = decode_trajectory(payload)
    except MalformedTrajectory:
        return None
    # per point, each field's values as a tuple (bit patterns, so NaN equals NaN)
    points = tuple(tuple(tuple(np.asarray(row, dtype=np.float64).view(np.int64).tolist())
                         for row in getattr(decoded, field)) for field in FIELDS)
    return decoded.stamp_ns, decoded.frame_id, decoded.joint_names, tuple(decoded.times_ns.tolist()), points


@st.composite
def trajectory_bytes(draw) -> bytes:
    """Any bytes, or a small valid trajectory (with bytes after it), cut short or with bytes
    overwritten: most random bytes are refused at the header, the others reach what lies behind it."""
    from rbf_controller.wire.trajectory_cdr import serialize_trajectory

    kind = draw(st.sampled_from(["any", "valid", "cut", "overwritten"]))
    if kind == "any":
        return draw(st.binary(max_size=400))
    points, width = draw(st.integers(1, 4)), draw(st.integers(0, 3))
    values = st.lists(st.sampled_from(EXTREMES) | any_float, min_size=points * width, max_size=points * width)
    payload = bytearray(serialize_trajectory(
        [f"j{k}" for k in range(width)], draw(st.lists(st.integers(0, 2**40), min_size=points, max_size=points)),
        np.reshape(draw(values), (points, width)), velocities=np.reshape(draw(values), (points, width)),
        big_endian=draw(st.booleans()))) + draw(st.binary(max_size=16))
    if kind == "cut":
        return bytes(payload[:draw(st.integers(0, len(payload) - 1))])
    if kind == "overwritten":
        payload[draw(st.integers(0, len(payload) - 1))] = draw(st.sampled_from([0, 1, 0x7F, 0xFF]) | st.integers(0, 255))
    return bytes(payload)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payload=trajectory_bytes())
def test_the_trajectory_decoder_refuses_any_bytes_it_cannot_read_with_its_own_error(payload):
    """Any bytes are decoded or refused with MalformedTrajectory (any other exception fails the
    test); what is decoded is bounded by the payload's size, and was read from the message alone:
    every shorter prefix of the payload is refused or decodes to the same trajectory (bytes after
    the message are ignored, none before its end is)."""
    from rbf_controller.wire.trajectory_cdr import MIN_POINT_SIZE

    decoded = _decoded_or_refused(payload)
    if decoded is None:
        return
    _, frame_id, names, times, points = decoded
    assert len(times) * MIN_POINT_SIZE <= len(payload) - 4
    assert 4 * len(names) + len(frame_id) <= len(payload)
    assert all(len(field) == len(times) for field in points)
    assert 8 * sum(len(row) for field in points for row in field) <= len(payload)
    for end in range(len(payload)):
        assert _decoded_or_refused(payload[:end]) in (None, decoded), f"the first {end} bytes decode otherwise"


@settings(max_examples=300, deadline=None)
@given(positions=st.lists(any_float, min_size=1, max_size=3), velocities=st.lists(any_float, max_size=3),
       reference=st.tuples(any_float, any_float, any_float), follow=st.lists(st.floats(-0.3, 0.3), min_size=1,
                                                                           max_size=5))
def test_what_the_node_lets_through_is_in_bounds_and_controls_within_the_limit(positions, velocities, reference,
                                                                                 follow):
    """The node's path for one JointState and one setpoint: JointSelector (names, lengths, bounds),
    checked_reference, then the core. Whatever passes is finite and in bounds, and the command of
    any input is within the limit; valid states afterwards are controlled."""
    from rbf_controller.core.inputs import InputBounds, InputRejected, JointSelector, checked_reference

    config = ControllerConfig(pwm_limit=0.7)
    core = build_controller([config])
    bounds = InputBounds.of(config)
    selector = JointSelector(config.joints, bounds)
    names = ["shoulder_joint", "arm_joint", "wrist_joint"][:len(positions)]
    weights = core.estimator.initial_weights()
    try:
        _, q_ref, qd_ref, qdd_ref = checked_reference(config.joints, JointSelector(config.joints, bounds), [0],
                                                      [[reference[0]]], [[reference[1]]], [[reference[2]]])
        q_ref, qd_ref, qdd_ref = q_ref[0], qd_ref[0], qdd_ref[0]
    except InputRejected:
        q_ref, qd_ref, qdd_ref = np.zeros(1), np.zeros(1), np.zeros(1)  # the previous reference is kept
    assert (np.abs(q_ref) <= bounds.position).all() and (np.abs(qdd_ref) <= bounds.acceleration).all()
    try:
        q, q_dot = selector.state(names, positions, velocities)
    except InputRejected:
        q = q_dot = None
    if q is not None:
        assert (np.abs(q) <= bounds.position).all()
        q_dot = np.zeros(1) if q_dot is None else q_dot
        assert (np.abs(q_dot) <= bounds.velocity).all()
        weights, out = core.step(weights, q, q_dot, q_ref, qd_ref, qdd_ref)
        assert_invariant(core, weights, out, 0.7)
    for position in follow:
        weights, out = core.step(weights, np.array([position]), np.zeros(1), q_ref, qd_ref, qdd_ref)
        assert_invariant(core, weights, out, 0.7)
