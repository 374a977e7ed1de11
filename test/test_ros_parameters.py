"""ros.parameters on a real rclpy node: descriptors from the table, start-up refusals with the
config's message, run-time changes validated by the same function, lower-only limits.

The nodes exchange no messages; its ROS domain is this file's row of ros_helpers.DOMAINS.
"""

from __future__ import annotations

import dataclasses

import pytest

from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real, per_joint

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from rbf_controller.ros.parameters import ConfigParameters, Param, declare_parameters, refuse_raised  # noqa: E402
from ros_helpers import domains_of  # noqa: E402

DOMAIN_ID = domains_of(__file__)[0]


@dataclasses.dataclass(frozen=True)
class Motor:
    """A small config with the kinds of parameters the nodes have."""

    joints: tuple = ("a", "b")
    mode: str = "fast"
    gain: float = 2.0
    steps: int = 4
    limit: tuple | float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))
        for param in PARAMS:
            if param.per_joint:
                object.__setattr__(self, param.attribute, per_joint(param.name, getattr(self, param.attribute),
                                                                     len(self.joints), param.check, **param.limits))
            elif param.check is not None:
                object.__setattr__(self, param.attribute, param.checked(getattr(self, param.attribute)))


PARAMS = (
    Param("joints", ["a", "b"], "joint names", read_only=True),
    Param("mode", "fast", "how it runs", check=check_choice, limits=dict(choices=("fast", "slow"))),
    Param("motor.gain", 2.0, "[1/s] gain", check=check_real, limits=dict(low=0.0, low_open=True, high=10.0),
          field="gain"),
    Param("steps", 4, "steps per call", check=check_int, limits=dict(low=1, high=100), read_only=True),
    Param("limit", 1.0, "[-] saturation", check=check_real, limits=dict(low=0.0, low_open=True, high=1.0),
          per_joint=True, lower_only=True),
)


@pytest.fixture
def make_node():
    contexts, nodes = [], []

    def make(**overrides):
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=DOMAIN_ID)
        contexts.append(context)
        node = rclpy.create_node("parameters_test", context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in overrides.items()])
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.destroy_node()
    for context in contexts:
        context.try_shutdown()


def test_descriptors_carry_description_range_and_flags(make_node):
    node = make_node()
    ConfigParameters(node, PARAMS, Motor)
    described = {d.name: d for d in node.describe_parameters([p.name for p in PARAMS])}
    gain = described["motor.gain"]
    assert gain.description == "[1/s] gain" and not gain.read_only and gain.dynamic_typing
    assert gain.additional_constraints == "(0, 10]"
    assert (gain.floating_point_range[0].from_value, gain.floating_point_range[0].to_value) == (0.0, 10.0)
    steps = described["steps"]
    assert steps.read_only and not steps.dynamic_typing and steps.additional_constraints == "integers [1, 100]"
    assert (steps.integer_range[0].from_value, steps.integer_range[0].to_value) == (1, 100)
    assert described["mode"].additional_constraints == "one of: fast, slow"
    limit = described["limit"]
    # one value or a list: dynamically typed, the range in the text only
    assert limit.dynamic_typing and not limit.floating_point_range and limit.additional_constraints == "(0, 1]"
    assert limit.description == "[-] saturation (one value or one per joint); at run time it may only be lowered"


def test_start_up_values_build_the_config_by_field(make_node):
    node = make_node(**{"motor.gain": 3, "limit": [0.5, 0.25], "mode": "slow"})
    parameters = ConfigParameters(node, PARAMS, Motor)
    # an integer for a real parameter is accepted (dynamic typing), then made a float by the config
    assert parameters.config == Motor(joints=("a", "b"), mode="slow", gain=3.0, steps=4, limit=(0.5, 0.25))
    assert parameters.values["limit"] == [0.5, 0.25]


@pytest.mark.parametrize("overrides, message", [
    ({"motor.gain": 20.0}, "motor.gain = 20 is out of range; allowed: (0, 10]"),  # outside the ROS range too
    ({"motor.gain": 0.0}, "motor.gain = 0 is out of range; allowed: (0, 10]"),  # inside it: the open bound
    ({"steps": 0}, "steps = 0 is out of range; allowed: integers [1, 100]"),
    ({"mode": "medium"}, "mode = 'medium' is not valid; allowed: fast, slow"),
    ({"limit": [0.5]}, "limit has 1 entries but there are 2 joints"),
    ({"steps": "many"}, "parameter steps: "),  # wrong type for a fixed-type parameter
])
def test_a_bad_start_up_value_is_refused_with_the_config_s_message(make_node, overrides, message):
    with pytest.raises(ConfigError) as refusal:
        ConfigParameters(make_node(**overrides), PARAMS, Motor)
    assert message in str(refusal.value)


def test_a_run_time_change_is_validated_by_the_same_function_and_a_refusal_changes_nothing(make_node):
    node = make_node()
    accepted = []
    parameters = ConfigParameters(node, PARAMS, Motor, on_accept=accepted.append, labels=lambda c: c.joints)
    before = parameters.config
    for change, reason in [({"mode": "medium"}, "mode = 'medium' is not valid"),
                           ({"motor.gain": 0.0}, "motor.gain = 0 is out of range"),
                           ({"limit": [0.5, 0.5, 0.5]}, "limit has 3 entries but there are 2 joints")]:
        (result,) = node.set_parameters([Parameter(name, value=value) for name, value in change.items()])
        assert not result.successful and reason in result.reason, result.reason
    (result,) = node.set_parameters([Parameter("steps", value=5)])
    assert not result.successful and "read-only" in result.reason
    assert parameters.config is before and accepted == []
    assert node.get_parameter("mode").value == "fast"

    (result,) = node.set_parameters([Parameter("motor.gain", value=4.0)])
    assert result.successful, result.reason
    assert parameters.config == dataclasses.replace(before, gain=4.0) and accepted == [parameters.config]


def test_a_lower_only_parameter_may_be_lowered_but_never_raised(make_node):
    node = make_node()
    parameters = ConfigParameters(node, PARAMS, Motor, labels=lambda c: c.joints)
    (result,) = node.set_parameters([Parameter("limit", value=[0.5, 0.8])])
    assert result.successful, result.reason
    (result,) = node.set_parameters([Parameter("limit", value=0.6)])
    assert not result.successful
    assert result.reason == ("limit = 0.6 for a would raise the running limit 0.5; a safety limit may only be "
                             "lowered while running (restart to raise it)")
    assert parameters.config.limit == (0.5, 0.8)


def test_refuse_raised_names_entries_without_labels():
    with pytest.raises(ConfigError, match=r"limit = 1 \(entry 1\) would raise the running limit 0.5"):
        refuse_raised(PARAMS, Motor(limit=(0.5, 0.5)), Motor(limit=(0.5, 1.0)))
    refuse_raised(PARAMS, Motor(limit=(0.5, 0.5)), Motor(limit=(0.1, 0.5)))


def test_a_parameter_without_default_reads_as_none_and_defaults_can_come_from_a_file(make_node):
    node = make_node()
    table = [Param("topics", Parameter.Type.STRING_ARRAY, "topics to record", read_only=True),
             Param("rate", 1.0, "[Hz] rate", check=check_real, limits=dict(low=0.0))]
    assert declare_parameters(node, table, defaults={"rate": 5.0}) == {"topics": None, "rate": 5.0}


def test_several_tables_on_one_node_each_check_their_own_names(make_node):
    node = make_node()
    first = ConfigParameters(node, PARAMS, Motor)
    other = [Param("period", 1.0, "[s] period", check=check_real, limits=dict(low=0.0, low_open=True))]

    @dataclasses.dataclass(frozen=True)
    class Timer:
        period: float = 1.0

        def __post_init__(self):
            other[0].checked(self.period)

    second = ConfigParameters(node, other, Timer)
    (result,) = node.set_parameters([Parameter("period", value=-1.0)])
    assert not result.successful and "period = -1 is out of range" in result.reason
    (result,) = node.set_parameters([Parameter("period", value=2.0)])
    assert result.successful and second.config.period == 2.0 and first.config == Motor()


def test_the_controller_takes_an_atomic_change_whole_or_not_at_all_and_builds_it_before_the_step(monkeypatch):
    """set_parameters_atomically hands the on-set callback all parameters at once: related
    values are validated together (each alone may be fine), and applied or refused together.
    The accepted change's core is built in the callback, so the step that applies it only swaps."""
    from rbf_controller.nodes import control_loop, controller as controller_module

    rclpy.init(domain_id=DOMAIN_ID)
    node = None
    try:
        node = controller_module.ControllerNode()
        running = node.config
        # Each alone is accepted; together they leave the link no inertia: both refused.
        (refused,) = [node.set_parameters_atomically([Parameter("nominal.com_distance", value=0.0),
                                                      Parameter("nominal.inertia", value=0.0)])]
        assert not refused.successful and "model inertia" in refused.reason, refused.reason
        (refused_too,) = [node.set_parameters_atomically([Parameter("kernel", value="imq"), Parameter("eta", value=20.0),
                                                          Parameter("mu", value=0.0)])]
        assert not refused_too.successful and "mu = 0 is out of range" in refused_too.reason
        assert node.parameters.config is running and node.get_parameter("kernel").value == "gaussian"
        assert node.get_parameter("nominal.com_distance").value == 0.35 and node.get_parameter("eta").value == 10.0

        (accepted,) = [node.set_parameters_atomically([Parameter("kernel", value="imq"), Parameter("eta", value=20.0),
                                                       Parameter("mu", value=50.0)])]
        assert accepted.successful, accepted.reason
        new = node.parameters.config
        assert (new.kernel, new.eta, new.mu) == ("imq", (20.0,), (50.0,))

        def no_build(configs):
            raise AssertionError("the step built a controller")

        monkeypatch.setattr(control_loop, "build_controller", no_build)
        assert node.loop.apply_config(new)  # what the next step does
        assert node.config is new and node.core.estimator.kernel_names == ("imq",)
    finally:
        if node is not None:
            node.loop.close()
            node.destroy_node()
        rclpy.shutdown()


def test_the_arm_controller_keeps_its_model_across_a_change_of_gains_and_builds_one_for_a_new_armature():
    """Building the URDF's Pinocchio model is most of a change's cost on the control thread (issue
    21: seven changes in a row had stalled the arm's loop): a change that leaves the model's
    fields as they were (gains, limits) keeps the running model; a change of one of them builds
    the model it asks for."""
    import numpy as np

    from rbf_controller.nodes.controller import ControllerNode
    from rbf_controller.paths import config_file

    rclpy.init(args=["test", "--ros-args", "--params-file", str(config_file("qarm4.yaml"))], domain_id=DOMAIN_ID)
    node = None
    try:
        node = ControllerNode()
        model = node.core.model
        q, q_dot = np.full(4, 0.1), np.zeros(4)
        inertia = model.inertia(q)
        for change in ([Parameter("eta", value=[12.0, 12.0, 12.0, 120.0])], [Parameter("lambda", value=35.0)],
                       [Parameter("pwm_limit", value=0.9)], [Parameter("torque_per_pwm", value=[9.0, 9.0, 9.0, 4.5])]):
            (result,) = node.set_parameters(change)
            assert result.successful, result.reason
            assert node.loop.apply_config(node.parameters.config)
            assert node.core.model is model and node.config.eta == (12.0, 12.0, 12.0, 120.0)
        (result,) = node.set_parameters([Parameter("nominal.armature", value=[0.008, 0.004, 0.004, 0.002])])
        assert result.successful, result.reason
        assert node.loop.apply_config(node.parameters.config)
        assert node.core.model is not model
        assert node.core.model.inertia(q)[0, 0] == pytest.approx(inertia[0, 0] + 0.004)
        np.testing.assert_array_equal(node.core.model.inertia(q)[1:, 1:], inertia[1:, 1:])
        assert np.isfinite(node.core.model.torque(q, q_dot, np.zeros(4))).all()
    finally:
        if node is not None:
            node.loop.close()
            node.destroy_node()
        rclpy.shutdown()
