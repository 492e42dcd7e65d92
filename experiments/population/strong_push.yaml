# strong_push with a population of people (issue 18): the strong push's magnitude, onset and
# direction vary per seed. Safety off as in strong_push, so the corrector's commands reach the log.
#   dancempc compare experiments/population/strong_push.yaml --seeds 50 --workers 2
name: strong_push_population
description: 40-80 N push from behind during CCL, k1 = 0.8, 8 rad/s wheels; varies per seed.
seed: 3
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  kind: scripted
  windows:
    - start_s: {dist: uniform, low: 1.0, high: 2.0}
      duration_s: 2.0
      ramp_s: 0.2
      magnitude_n: {dist: normal, mean: 60.0, std: 10.0, low: 40.0, high: 80.0}
      direction: {dist: uniform, low: -0.2, high: 0.2}
drive:
  wheel_speed_limit_radps: 8.0
intent:
  admittance: {damping_ns_per_m: 60.0}
corrector:
  paper: {k1: 0.8}
  mpc: {k1: 0.8}
safety:
  enabled: false
