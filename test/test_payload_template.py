"""The pre-serialized hot messages decode, with rclpy's own deserializer, to what was meant."""

import math

import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from rbf_controller.ros.common import PayloadTemplate
from sim_plant.plant_node import QARM_JOINTS


def joint_state_template(joint: int) -> PayloadTemplate:
    message = JointState(name=list(QARM_JOINTS), position=[0.0] * 5, velocity=[0.0] * 5, effort=[0.0] * 5)
    message.header.frame_id = "base"
    return PayloadTemplate(message, [
        ("i", lambda m, v: setattr(m.header.stamp, "sec", v)),
        ("I", lambda m, v: setattr(m.header.stamp, "nanosec", v)),
        *[("d", lambda m, v, field=field: getattr(m, field).__setitem__(joint, v))
          for field in ("position", "velocity", "effort")]])


@pytest.mark.parametrize("joint", range(5))
def test_a_patched_joint_state_decodes_to_the_values_patched_in(joint):
    template = joint_state_template(joint)
    for sec, nanosec, values in [(0, 0, (0.0, -0.0, 1e-300)), (1_700_000_000, 999_999_999, (1.25, -3.5, 40.0)),
                                 (2**31 - 1, 1, (math.pi, -math.inf, math.nan))]:
        decoded = deserialize_message(template.payload(sec, nanosec, *values), JointState)
        assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (sec, nanosec)
        assert list(decoded.name) == QARM_JOINTS and decoded.header.frame_id == "base"
        got = [decoded.position[joint], decoded.velocity[joint], decoded.effort[joint]]
        assert [repr(v) for v in got] == [repr(float(v)) for v in values]  # bit for bit, NaN and -0.0 too
        others = [v for field in (decoded.position, decoded.velocity, decoded.effort)
                  for k, v in enumerate(field) if k != joint]
        assert others == [0.0] * 12


def test_a_patched_command_decodes_with_its_layout():
    command = Float64MultiArray(data=[0.0] * 3)
    command.layout.dim = [MultiArrayDimension(label="a,b,c", size=3, stride=3)]
    template = PayloadTemplate(command, [("d", lambda m, v, i=i: m.data.__setitem__(i, v)) for i in range(3)])
    decoded = deserialize_message(template.payload(0.5, -1.0, 0.25), Float64MultiArray)
    assert list(decoded.data) == [0.5, -1.0, 0.25]
    assert decoded.layout.dim[0].label == "a,b,c" and decoded.layout.dim[0].size == 3


def test_a_field_that_cannot_be_located_is_refused():
    # the setter writes nowhere the serializer looks: the sentinel never shows up
    with pytest.raises(RuntimeError, match="cannot locate a field of Float64MultiArray"):
        PayloadTemplate(Float64MultiArray(data=[0.0]), [("d", lambda m, v: None)])
