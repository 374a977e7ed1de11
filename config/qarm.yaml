# A real Quanser QArm instead of the simulated joint: what differs from the study's settings.
# The controller's gains are its defaults (config/controller.yaml holds the same values).
#
#   controller --ros-args --params-file config/qarm.yaml \
#       -r joint_states:=/qarm/joint_states -r joint_pwm_cmd:=/qarm/joint_pwm_cmd
#
# The `plant` section makes the simulated joint look like that driver from outside, to try the
# same command without the robot:
#
#   plant --ros-args --params-file config/qarm.yaml \
#       -r joint_states:=/qarm/joint_states -r joint_pwm_cmd:=/qarm/joint_pwm_cmd
controller:
  ros__parameters:
    joints: [shoulder_joint]        # picked by name out of the driver's five joints
    # The driver publishes at 200 Hz. The adaptation follows the JointState stamps whatever this
    # says; rate_hz is the first step's interval and the timeout's base until the rate is measured.
    rate_hz: 200.0
    # state_timeout: 0 (default) = 5 periods of the measured rate (25 ms at 200 Hz).
    # state_reliability: auto (default) = best effort on the wall clock, which matches a driver
    # publishing either best effort (the sensor-data convention) or reliable.
    # velocity_source: auto (default) = the driver's velocity, or an estimate from the positions
    # (filtered difference, velocity_cutoff_hz 50 Hz) when its JointState carries none.
    # The shoulder's limits are ±85°: a measurement beyond ±100° (1.75 rad) is no shoulder
    # angle but a fault (a wrong joint, a unit error, a bit flip): refused, PWM 0. The limits can
    # be lowered while running, never raised (restart to raise them).
    max_position: 1.75              # [rad]
    # The shoulder's limits, ±17π/36 rad (±85°, Quanser's): a reference closer than limit_margin
    # to them is refused (the previous one is kept), and within the margin the joint is never
    # driven further outward (PWM 0, flagged limit_guard in controller_state).
    position_min: -1.4835298641951802  # [rad]
    position_max: 1.4835298641951802   # [rad]
    limit_margin: 0.05              # [rad] (2.9°)
    max_velocity: 20.0              # [rad/s]
    pwm_limit: 1.0                  # the driver's duty cycle range; lower it for first trials
    # command_joints: if the driver's PWM mode wants one value per joint, list them in its order,
    # e.g. [base_joint, shoulder_joint, arm_joint, wrist_joint]; joints not controlled get PWM 0,
    # which on the arm means unpowered: support them before starting.
plant:
  ros__parameters:
    # The driver as the controller sees it: 200 Hz, best-effort sensor QoS, no velocity (the
    # hardest case: the controller has to estimate it), the QArm's five joint names.
    sample_period: 0.005            # [s] 200 Hz
    state_reliability: best_effort
    publish_velocity: false
