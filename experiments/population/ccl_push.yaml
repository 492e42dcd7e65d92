# ccl_push with a population of people: how hard, when, how long and from which side they push
# varies from seed to seed (issue 18). Each seed draws one person; both modes meet the same one.
#   dancempc compare experiments/population/ccl_push.yaml --seeds 50 --workers 2
name: ccl_push_population
description: Push from behind during CCL; magnitude, onset, duration and direction vary per seed.
seed: 1
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  kind: scripted
  windows:
    - start_s: {dist: uniform, low: 1.0, high: 2.0}
      duration_s: {dist: uniform, low: 1.5, high: 2.5}
      ramp_s: 0.3
      magnitude_n: {dist: normal, mean: 30.0, std: 6.0, low: 10.0, high: 50.0}
      direction: {dist: uniform, low: -0.35, high: 0.35}  # angle from body +x [rad], about +-20 deg
corrector:
  paper: {k1: 0.6}
  mpc: {k1: 0.6}
