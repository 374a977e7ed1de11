"""The channel map of the qarm_usb board, as Quanser's `pal.products.qarm.QArm` uses it.

Indices 0-4 of every group are base, shoulder, elbow (arm_joint), wrist, gripper.

Read (one sample = these 25 values; `SAMPLE_INDEX` maps a channel to its place):
    analog 5-9           joint currents [A]
    other  1000-1004     positions [rad] (gripper: its position, 0.1 open ... 0.9 closed)
    other  3000-3004     speeds [rad/s]
    other  10000-10004   temperatures [°C] (the unit is ASSUMED; Quanser's docs read do not say)
    other  11000-11004   measured PWM duty cycle [-1, 1]
Write (other):
    1000-1003            position commands [rad] (joints in position mode)
    1004                 gripper command, 0.1 open ... 0.9 closed
    11000-11003          PWM duty cycle [-1, 1] (joints in PWM mode)
    11005-11007          base LED, red, green, blue in [0, 1]
"""

from __future__ import annotations

ANALOG_READ = tuple(range(5, 10))
OTHER_READ = (tuple(range(1000, 1005)) + tuple(range(3000, 3005)) + tuple(range(10000, 10005))
              + tuple(range(11000, 11005)))
READ_CHANNELS = ANALOG_READ + OTHER_READ
# A sample vector: currents 0-4, positions 5-9, speeds 10-14, temperatures 15-19, PWM 20-24.
SAMPLE_INDEX = {channel: index for index, channel in enumerate(READ_CHANNELS)}
CURRENT, POSITION, SPEED, TEMPERATURE, MEASURED_PWM = (slice(0, 5), slice(5, 10), slice(10, 15),
                                                       slice(15, 20), slice(20, 25))
SAMPLE_SIZE = len(READ_CHANNELS)

POSITION_COMMAND = tuple(range(1000, 1004))
GRIPPER_COMMAND = 1004
PWM_COMMAND = tuple(range(11000, 11004))
LED_COMMAND = tuple(range(11005, 11008))
OTHER_WRITE = POSITION_COMMAND + (GRIPPER_COMMAND,) + PWM_COMMAND + LED_COMMAND
