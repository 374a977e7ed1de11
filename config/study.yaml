# The 12-trial study of doc/study.md: 3 references x 4 controllers, everything but the kernel
# identical. Controller and plant come from the two files named here (paths relative to this file).
controller_file: controller.yaml
plant_file: plant.yaml
duration: 62.0                      # [s] per trial, sampled at the controller's rate (500 Hz)
kernels: [none, gaussian, laplacian, imq]
# The source gives no amplitudes or periods. These stay well inside the shoulder's ±85° limits:
# ±0.35 rad (±20°) about the upright home position, a 10 s period (5 s between square steps, long
# enough to settle), and 1 s at home before the wave starts.
references:
  square:   {amplitude: 0.35, period: 10.0, offset: 0.0, start_delay: 1.0}
  triangle: {amplitude: 0.35, period: 10.0, offset: 0.0, start_delay: 1.0}
  sine:     {amplitude: 0.35, period: 10.0, offset: 0.0, start_delay: 1.0}
