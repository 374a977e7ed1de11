# The 4-DOF study (doc/study.md): the whole QArm, every joint tracking its wave at once, 3
# references x 4 controllers, everything but the kernel identical. The controller is the coupled
# one of config/qarm4.yaml (its `controller` section: Pinocchio's model of urdf/qarm.urdf); the
# plant is the MuJoCo twin of the same file (its `plant` section), carrying a payload that the
# controller's model does not know.
model: qarm4
controller_file: qarm4.yaml
plant_file: qarm4.yaml
plant:
  # A 0.2 kg point mass at the gripper (0.88 N·m more at the shoulder at home): the mismatch the
  # estimators have to learn, with the twin's friction and back-EMF damping.
  payload_mass: 0.2               # [kg]
duration: 62.0                    # [s] per trial, at the controller's 500 Hz
kernels: [none, gaussian, laplacian, imq]
# Each joint's wave lags the base's by this many periods (it holds its home position until its
# own start, so nothing jumps), and from then on all four move together with phases offset: the
# coupling terms of M(q) and C(q, q') change sign during a trial instead of adding up.
phase_lags: [0.0, 0.125, 0.25, 0.375]
# The single-link study's waves: ±0.35 rad (±20°) about the L-shaped home pose, inside every
# joint's limits (the tightest: the shoulder's ±85°), 10 s period, 1 s at home before the base starts.
references:
  square:   {amplitude: 0.35, period: 10.0, offset: 0.0, start_delay: 1.0}
  triangle: {amplitude: 0.35, period: 10.0, offset: 0.0, start_delay: 1.0}
  sine:     {amplitude: 0.35, period: 10.0, offset: 0.0, start_delay: 1.0}
