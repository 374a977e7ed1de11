# The simulated QArm shoulder joint (doc/method.md, "The simulated joint"). A ROS 2 parameter file: the `plant`
# executable takes it with --params-file, and the offline study reads the same section.
# Angles are measured from the upright link, so gravity pulls the link away from 0.
plant:
  ros__parameters:
    joint_name: shoulder_joint      # name used by Quanser's QArm ROS 2 driver
    # Rigid body: the values of the source study (doc/study.md).
    mass: 5.0                       # m [kg]
    com_distance: 0.35              # r [m], axis to centre of mass
    link_length: 0.7                # l [m], axis to tip (where a payload sits)
    inertia: 0.051                  # I [kg·m²] about the centre of mass
    gravity: 9.81                   # g [m/s²]
    # Parameter mismatch: a payload at the tip that the controller's nominal model does not know.
    # 0 reproduces the study (no payload); e.g. 0.5 kg adds 0.245 kg·m² and 3.4 N·m of gravity.
    payload_mass: 0.0               # [kg]
    # Friction. The source's digital twin emulates joint friction but publishes no values; these
    # are assumptions of the order seen on geared servo joints: Coulomb friction about 2.5 % of the
    # 40 N·m actuator range, and viscous friction giving 0.5 N·m at 1 rad/s.
    viscous_friction: 0.5           # b [N·m·s/rad]
    coulomb_friction: 1.0           # F_c [N·m]
    friction_smoothing_velocity: 0.01  # v_s [rad/s] in tanh(q'/v_s): below ~1 °/s friction fades out
    # Actuator: torque per unit duty cycle, saturating at |PWM| = 1. Assumption: 40 N·m, so that
    # holding the link horizontal against gravity (m r g = 17.2 N·m) takes PWM 0.43 and the actuator
    # saturates on the square steps, as it does on the real arm (the shoulder servo draws up to 8.8 A).
    torque_per_pwm: 40.0            # [N·m]
    # QArm shoulder limits from the vendor documentation: ±17π/36 rad (±85°).
    position_min: -1.4835298641951802  # [rad]
    position_max: 1.4835298641951802   # [rad]
    # Encoder: the QArm joints are smart servos; 4096 counts per revolution (12 bit) is assumed
    # here (resolution 0.088°). 0 switches quantisation off.
    encoder_counts_per_rev: 4096
    # Optional sensor noise, seeded so every run repeats exactly. Off by default, as in the
    # digital twin of the source; set e.g. 0.0005 rad / 0.005 rad/s to study its effect.
    position_noise_std: 0.0         # [rad]
    velocity_noise_std: 0.0         # [rad/s]
    noise_seed: 0
    # Sample-and-hold at the control rate (500 Hz, doc/study.md) with finer internal integration:
    # 4 semi-implicit Euler steps of 0.5 ms, far below the fastest time constant (friction
    # smoothing: M v_s / F_c ≈ 6.6 ms).
    sample_period: 0.002            # [s]
    substeps: 4
    # Home position every trial starts from, at rest (doc/study.md).
    home_position: 0.0              # [rad]
