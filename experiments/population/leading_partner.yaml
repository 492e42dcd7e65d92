# leading_partner with a population of partners (issue 18): how stiffly and how damped they hold
# the handle and how far ahead of the music they lead varies per seed.
#   dancempc compare experiments/population/leading_partner.yaml --seeds 50 --workers 2
name: leading_partner_population
description: A partner leading CCL + CCR on a 25% larger path; impedance and lead vary per seed.
seed: 5
reference:
  routine:
    - {step: CCL, duration_s: 5.0}
    - {step: CCR, duration_s: 5.0}
human:
  kind: leading
  leading:
    stiffness_n_per_m: {dist: normal, mean: 150.0, std: 40.0, low: 60.0, high: 300.0}
    damping_ns_per_m: {dist: uniform, low: 20.0, high: 60.0}
    force_limit_n: 80.0
    scale: 1.25
    time_shift_s: {dist: uniform, low: 0.1, high: 0.5}
corrector:
  paper: {k1: 0.6}
  mpc: {k1: 0.6}
