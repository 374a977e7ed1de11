"""What the two users of the QArm's HIL card share on the ROS side: `qarm_driver` (the driver
node) and the controller with `hardware:=qarm_hil` (the control step inside the card's loop).

The rows of the parameters both declare under the same names, defaults and ranges (`card_rows`,
`EMULATOR_PARAMETERS`), the emulator's BoardSettings built from them, and the JointState of the
five QArm joints that both publish, serialized once.
"""

from __future__ import annotations

import dataclasses

from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from rbf_controller.core.parameter_table import Param
from rbf_controller.core.validation import check_choice, check_real
from rbf_controller.hardware.qarm_board import QARM_JOINTS
from rbf_controller.hardware.safety import SAFETY_LIMITS
from rbf_controller.ros.common import PayloadTemplate

HIL_CHOICES = ("quanser", "emulator")


def read_only(rows) -> tuple:
    return tuple(dataclasses.replace(row, read_only=True) for row in rows)


def card_rows(prefix: str = "") -> dict[str, Param]:
    """The card's and the driver's safety parameters, by name, each description after `prefix`
    (the controller's say "hardware qarm_hil: ")."""
    return {row.name: row for row in read_only((
        Param("hil", "quanser", f"{prefix}the HIL API: quanser (Quanser's quanser.hardware, the real arm) or "
                                "emulator (sim_plant.hil_emulator, the emulator.* parameters)",
              check=check_choice, limits=dict(choices=HIL_CHOICES)),
        Param("board_identifier", "0", f"{prefix}the qarm_usb card's identifier (\"0\": the first arm on USB)"),
        Param("command_timeout", 0.02, f"{prefix}[s] PWM 0 when the latest valid command is older than this (then "
                                       "at most command_timeout + one period after the last command)",
              check=check_real, limits=SAFETY_LIMITS["command_timeout"], constraints="> 1 / rate_hz"),
        Param("temperature_limit", 70.0, f"{prefix}[°C] PWM 0 on every PWM joint once a motor is hotter, latched "
                                         "until restart (ASSUMED default; check the servos' rating)",
              check=check_real, limits=SAFETY_LIMITS["temperature_limit"]),
    ))}


EMULATOR_PARAMETERS = read_only((
    Param("emulator.backing", "single_link", "hil emulator: single_link (the simulated joint of config/plant.yaml "
                                             "on one joint, the others ideal position servos) or qarm4 (the "
                                             "MuJoCo twin, config/qarm4.yaml)",
          check=check_choice, limits=dict(choices=("single_link", "qarm4"))),
    Param("emulator.clock", "realtime", "hil emulator: realtime (samples on the monotonic clock) or lockstep "
                                        "(as fast as the loop reads)",
          check=check_choice, limits=dict(choices=("realtime", "lockstep"))),
    Param("emulator.plant_file", "", "hil emulator: the backing's parameter file (its plant: section); \"\" = the "
                                     "shipped one"),
    Param("emulator.single_link_joint", "", "hil emulator, single_link: the QArm joint it is; \"\" = the plant "
                                            "file's joint_name (shoulder_joint)"),
    Param("emulator.initial_position", Parameter.Type.DOUBLE_ARRAY, "hil emulator: [rad] the four joints at "
                                                                    "power-up; not set = the plant's home"),
    Param("emulator.faults", Parameter.Type.STRING_ARRAY, "hil emulator: scheduled faults, e.g. 'unplug at=500', "
                                                          "'corrupt channel=1001 value=nan count=5 time=2', "
                                                          "'hot joint=1 temperature=90 time=3' (doc/hil.md)"),
))


def emulator_settings(values: dict):
    """The emulator's BoardSettings from the emulator.* parameter values (ConfigError if refused)."""
    from sim_plant.hil_emulator import BoardSettings

    plain = {name.removeprefix("emulator."): value for name, value in values.items()}
    plain["faults"] = tuple(plain.get("faults") or ())
    if not plain.get("initial_position"):
        plain["initial_position"] = None
    return BoardSettings.from_mapping(plain)


def joint_state_template() -> PayloadTemplate:
    """The JointState of the five QArm joints, serialized once: payload(sec, nanosec, *position(5),
    *velocity(5), *effort(5))."""
    message = JointState(name=list(QARM_JOINTS))
    for field in ("position", "velocity", "effort"):
        setattr(message, field, [0.0] * len(QARM_JOINTS))
    return PayloadTemplate(message, [
        ("i", lambda m, v: setattr(m.header.stamp, "sec", v)),
        ("I", lambda m, v: setattr(m.header.stamp, "nanosec", v)),
        *[("d", lambda m, v, field=field, joint=joint: getattr(m, field).__setitem__(joint, v))
          for field in ("position", "velocity", "effort") for joint in range(len(QARM_JOINTS))]])
