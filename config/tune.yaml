# Kernel tuning (`tune`, issue 11): the search space of each kernel, the uncertain plants the
# fronts' points are re-scored on, and the default weighting of the "best point".
# Read by rbf_controller.tuning.space.SearchSpace.from_file. Every range is {low, high, log}:
# log: true samples the logarithm uniformly (for a gain whose effect is multiplicative).
# Each range must lie inside what the controller accepts for the parameter (core/config.py,
# PER_JOINT_PARAMETERS); the study's shared tuning (config/controller.yaml) lies inside every range,
# so it can be marked on the fronts.

# λ is the error dynamics' bandwidth, not a property of the estimator: the study fixes it at 30 1/s
# for every kernel. false keeps the controller's value; true tunes it in space.lambda.
tune_lambda: false

space:
  # η: adaptation gain. The study's 10 sits in the middle of four decades: below 0.1 the weights
  # hardly move within a 62 s trial (the estimator does nothing), above 1000 the weight updates per
  # sample (η·s·φ·dt with s ≈ 0.3 rad/s) reach μ within a few samples (chattering on the square).
  eta: {low: 0.1, high: 1000.0, log: true}
  # γ: width factor, σ = γ·2/(n-1). Below 0.2 the neurons barely overlap (gaps between centres
  # where every activation is ~0); above 5 each one covers the whole [-1, 1] range and they become
  # nearly collinear. The study uses 1 (neighbours overlap at one width).
  gamma: {low: 0.2, high: 5.0, log: true}
  # n: neurons per joint. 3 is the fewest that still resolve sign and magnitude of s̄; beyond 24
  # the bank's padded arrays cost more than the resolution gains on a one-dimensional input. The
  # study uses 6.
  neurons: {low: 3, high: 24, log: false}
  # μ: bound on ‖w‖ [rad/s²]. The model error of the study's joint (friction up to 1.5 N·m over
  # M ≈ 0.66 kg·m², a few rad/s²; with a payload up to ~10 rad/s²) needs μ of at least a few;
  # above 1000 the bound no longer limits anything a 40 N·m actuator can follow. The study: 100.
  mu: {low: 1.0, high: 1000.0, log: true}
  # s_scale: s̄ = clip(s/s_scale, -1, 1) [rad/s]. On the smooth references |s| is a few 0.01 to
  # 0.3 rad/s, on a square step about 20 rad/s: 0.05 puts the smooth regime across the whole
  # network, 20 maps even a step inside it. The study uses 1.
  s_scale: {low: 0.05, high: 20.0, log: true}
  # λ [1/s], only with tune_lambda: true. Above 5 the error decays within the 5 s between steps;
  # 150 is the highest that stays well below the 500 Hz control rate's Nyquist limit (λ·dt ≤ 0.3).
  lambda: {low: 5.0, high: 150.0, log: true}

# The plants the model does not know: each draw is config/plant.yaml with these replaced, uniform
# in each range, seeded; the controller keeps its nominal model (no payload, 40 N·m per PWM).
robustness:
  draws: 32                        # plant draws per re-evaluation; 32 gives a 95 % interval of about ±0.35 std
  seed: 2024
  payload_mass: [0.0, 1.0]         # [kg] at the tip: up to 0.49 kg·m² more inertia and 6.9 N·m more gravity
  friction_scale: [0.5, 2.0]       # × viscous and Coulomb friction together: the twin's friction is an assumption
  torque_per_pwm_scale: [0.9, 1.1] # × the actuator gain: ±10 %, the spread of servo motor constants
  noise: true                      # sensor noise on, each draw its own noise_seed
  position_noise_std: 0.0005       # [rad] (0.03°, about a third of an encoder count)
  velocity_noise_std: 0.005        # [rad/s] (the driver's filtered velocity estimate)

# The default weighting of the "best point" of a front (the tune command may take another; how it
# scales the objectives before weighting is its choice, stated in its report). Non-negative, not
# all zero. Objectives: tracking_deg (mean RMS_e over sine and triangle), overshoot_pct and
# settling_s (the square), effort_ratio (RMS_PWM over the baseline's). Tracking first: it is what
# the estimator is for; the transient second, since the study's finding is the overshoot it costs.
weights:
  tracking: 1.0
  overshoot: 0.5
  settling: 0.5
  effort: 0.25
