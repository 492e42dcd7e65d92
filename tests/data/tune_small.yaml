# A small, fast tuning spec for tests: paper mode, 1.0 s of ccl_push with an early push.
name: tune_small
description: Paper-mode k1 and admittance damping on a short push (test fixture).
experiments:
  - path: ../../experiments/ccl_push.yaml
set:
  duration_s: 1.0
  plant.kind: linear
  estimator.calibration_samples: 20
  human.windows.0.start_s: 0.2
  human.windows.0.duration_s: 0.8
  human.windows.0.ramp_s: 0.2
search:
  corrector.paper.k1: {type: float, low: 0.0, high: 1.0}
  intent.admittance.damping_ns_per_m: {type: log, low: 30.0, high: 600.0}
objective:
  minimize: {force_rms_n: 1.0, track_rms_m: 100.0}
n_trials: 8
sampler: {kind: tpe, n_startup_trials: 4}
seed: 3
include_base: false
figures: false
