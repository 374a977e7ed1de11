# The whole 4-DOF QArm: the coupled controller (`controller`) and its simulated arm (`plant`, a
# MuJoCo twin of urdf/qarm.urdf; doc/method.md). A ROS 2 parameter file like config/plant.yaml:
#
#   plant --ros-args -p model:=qarm4
#   controller --ros-args --params-file config/qarm4.yaml
#
# Per-joint lists are in the order of the joints; ROS wants every entry of a list written as a float.
controller:
  ros__parameters:
    # The nominal model M^(q), bias^(q, q') of these joints from the URDF, by Pinocchio.
    model: urdf
    urdf: qarm.urdf
    joints: [base_joint, shoulder_joint, arm_joint, wrist_joint]
    # The gearmotors' reflected rotor inertia, which the URDF does not hold: the same ASSUMED
    # values as the twin's armature below (a datasheet figure a user has for their motors). On
    # the wrist it is 8x the link's own inertia; without it the law would ask for a tenth of the
    # torque the wrist needs.
    nominal.armature: [0.004, 0.004, 0.004, 0.002]     # [kg·m²]
    # The actuators' torque per unit duty cycle, as the twin's torque_per_pwm (ASSUMED, below).
    torque_per_pwm: [10.0, 10.0, 10.0, 5.0]            # [N·m]
    # Gains, neurons and width: the single-link study's (config/controller.yaml), but for two
    # things the wrist's small inertia (0.0022 kg·m² with its armature) asks for.
    # λ: the law's restoring torque for an error e is about λ² M e; against the wrist's dry
    # friction (0.125 N·m) λ = 30 leaves e up to 0.125 / (30² · 0.0022) = 3.6° unanswered, so the
    # wrist gets λ = 100 (0.3°). The other joints' friction is far smaller against their inertia.
    # The weight bound μ is an acceleration [rad/s²]: it must cover the model error d_i the
    # estimator learns, which is torque over inertia. The study's 100 covers base, shoulder and
    # elbow (friction and back-EMF at the sine's speed: 8, 3 and 11 rad/s², the payload 4 and
    # 14 more), not the wrist, whose 0.33 N·m over 0.0022 kg·m² is 144 rad/s². The wrist gets
    # ten times μ, and ten times η so that its weights learn at the same rate relative to μ.
    lambda: [30.0, 30.0, 30.0, 100.0]
    eta: [10.0, 10.0, 10.0, 100.0]
    mu: [100.0, 100.0, 100.0, 1000.0]
    neurons: 6
    gamma: 1.0
    s_scale: 1.0
    # Inputs beyond the widest joint's limit (the base's ±170°) plus 30° are faults, not angles.
    max_position: 3.5               # [rad]
    # The joint limits are the URDF's (base ±170°, shoulder ±85°, elbow -95°..75°, wrist ±160°);
    # position_min/position_max could only tighten them. A reference closer than limit_margin to
    # a limit is refused, and within the margin a joint is never driven further outward.
    limit_margin: 0.05              # [rad] (2.9°)
plant:
  ros__parameters:
    # The rigid bodies (masses, inertias, kinematics, joint limits) are the URDF's; this section
    # holds what the twin adds to them.
    urdf: qarm.urdf                 # in the package's urdf/ folder (or a path)
    # The driver's joint names (Quanser's QArm ROS 2 driver) of the URDF's four revolute joints;
    # its fifth, gripper_joint, is fixed in the URDF and reported as 0.
    joint_names: [base_joint, shoulder_joint, arm_joint, wrist_joint]
    # Actuators: torque per unit duty cycle, saturating at |PWM| = 1. ASSUMED: the stall torque of
    # Dynamixel-class smart servos (about 10 N·m for the XM540 size, 5 N·m for the smaller wrist
    # servo), the same values as the URDF's effort limits. Holding the arm's L-shaped home pose
    # takes 2.5 N·m at the shoulder (PWM 0.25): the arm can move its 2 kg, and saturates on steps.
    torque_per_pwm: [10.0, 10.0, 10.0, 5.0]     # [N·m]
    # Viscous damping, two parts. (1) Back-EMF: PWM sets the motor's voltage, so the torque per
    # PWM is a stall torque that falls to 0 at the no-load speed ω_0: b_emf = k_pwm / ω_0. ASSUMED
    # ω_0 = 6 rad/s (the URDF's velocity limit, the order of Dynamixel-class servos): 1.667 N·m·s/rad
    # (0.833 for the wrist). Without it a joint at full PWM would reach 80 rad/s. (2) Mechanical
    # friction, ASSUMED at the single link's ratio (config/plant.yaml: 0.5 N·m·s/rad for 40 N·m):
    # 0.125 (0.0625). Sum, rounded:
    damping: [1.79, 1.79, 1.79, 0.9]            # [N·m·s/rad]
    # Dry (Coulomb) friction, MuJoCo's frictionloss. ASSUMED at the single link's ratio: 2.5 % of
    # each actuator's torque range (config/plant.yaml: 1 N·m of 40 N·m).
    friction_loss: [0.25, 0.25, 0.25, 0.125]    # [N·m]
    # Armature: the rotor's inertia reflected through the gearhead, J_rotor N². Not published;
    # ASSUMED: a small coreless motor's rotor (~1e-7 kg·m², the order of Maxon's 16-22 mm motors'
    # datasheets) behind a ~200:1 gearhead gives 0.004 kg·m²; half of that for the wrist's
    # smaller servo. Geared servos' reflected inertia exceeding the link's own (0.00024 kg·m² for
    # the wrist) is typical.
    armature: [0.004, 0.004, 0.004, 0.002]      # [kg·m²]
    gravity: 9.81                   # g [m/s²]
    # Parameter mismatch: a point mass at the gripper frame (0.45 m ahead of the shoulder at the
    # home pose) that the controller's nominal model does not know. 0: no payload; e.g. 0.2 kg
    # adds 0.2 · 9.81 · 0.45 = 0.88 N·m at the shoulder, 0.78 N·m at the elbow.
    payload_mass: 0.0               # [kg]
    # Encoder: 4096 counts per revolution (12 bit) ASSUMED, as for the single link (resolution
    # 0.088°). 0 switches quantisation off.
    encoder_counts_per_rev: 4096
    # Optional sensor noise, seeded so every run repeats exactly; off by default as in
    # config/plant.yaml.
    position_noise_std: 0.0         # [rad]
    velocity_noise_std: 0.0         # [rad/s]
    noise_seed: 0
    # Sample-and-hold at the control rate (500 Hz, as the single-link study) with MuJoCo steps of
    # 0.5 ms inside: RK4, whose energy drift over 5 s without friction is 6e-9 J of 3.7 J (test_arm_twin;
    # implicitfast: 0.07 J), 4 steps per time constant of the joint limits' constraint (2 ms, sim_plant.arm).
    sample_period: 0.002            # [s]
    substeps: 4
    integrator: RK4
    # Home position every trial starts from, at rest: the L-shaped pose at q = 0.
    home_position: [0.0, 0.0, 0.0, 0.0]         # [rad]
