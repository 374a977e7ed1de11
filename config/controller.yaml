# Controller settings of the source study (doc/study.md), as a ROS 2 parameter file:
#   controller --ros-args --params-file config/controller.yaml -p kernel:=laplacian
# Per-joint values may be one number for every joint or a list, one entry per joint.
controller:
  ros__parameters:
    joints: [shoulder_joint]        # picked by name from joint_states; PWM is sent in this order
    kernel: gaussian                # gaussian | laplacian | imq | none (baseline, d^ = 0)
    rate_hz: 500.0                  # control rate [Hz]
    lambda: 30.0                    # λ [1/s]
    eta: 10.0                       # η, adaptation gain
    mu: 100.0                       # μ, bound on ‖w‖ [rad/s²]
    neurons: 6                      # n
    gamma: 1.0                      # γ, width factor: σ = γ·2/(n-1) = 0.4; the same for all kernels
    # s̄ = clip(s / s_scale, -1, 1). The source does not say how it normalises s. 1 rad/s maps the
    # tracking regime (|s| of a few 0.01 to 0.3 rad/s on the smooth references) onto the inner
    # neurons, while the large s of a square step (λ·step ≈ 20 rad/s) saturates at the outer
    # neuron instead of driving every weight at once.
    s_scale: 1.0                    # [rad/s]
    torque_per_pwm: 40.0            # the controller's estimate of the actuator gain [N·m]
    pwm_limit: 1.0                  # |PWM| saturation [-]; at run time it may only be lowered
    # Input bounds: a JointState or reference beyond them is refused (PWM 0), so no finite but
    # absurd value (1e308 from a bit flip) reaches the law. Lower only at run time, like pwm_limit.
    max_position: 3.5               # [rad] the QArm's widest joint (base, ±170° = ±2.97 rad) + 30°
    max_velocity: 20.0              # [rad/s] about 3× the fastest motion of the study (6.1 rad/s)
    max_acceleration: 1000.0        # [rad/s²] of a reference
    # The joint's limits, the shoulder's ±85° (config/plant.yaml): a reference closer than
    # limit_margin to them is refused, and the joint within the margin is never driven outward
    # (PWM 0 there, flagged limit_guard in controller_state).
    position_min: -1.4835298641951802  # [rad]
    position_max: 1.4835298641951802   # [rad]
    limit_margin: 0.05              # [rad] (2.9°)
    nominal:                        # the controller's model M^, f^ (the study's values, no payload)
      mass: 5.0                     # [kg]
      com_distance: 0.35            # [m]
      link_length: 0.7              # [m]
      inertia: 0.051                # [kg·m²]
      payload_mass: 0.0             # [kg]
      gravity: 9.81                 # [m/s²]
