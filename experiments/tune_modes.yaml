# Tune the shared intent chain and each corrector's k1 for every mode a comparison runs, so that
# paper, paper_feedback and MPC are compared each at its best (issue 19, "a fair comparison").
#
#   dancempc tune experiments/tune_modes.yaml --workers 2        # runs/tune-tune_modes/<mode>/
#
# Tuned on ccl_push (the paper's push) and partners/default (a leading partner); check the tuned
# values on the scenarios left out: leading_partner and the other experiments/partners/*.yaml.
# Each mode searches only the keys it reads (docs/tuning.md, "Every mode, tuned alike").
name: tune_modes
description: Admittance damping, force-map saturation and k1, for paper, paper_feedback and MPC.
experiments:
  - path: ccl_push.yaml
  - path: partners/default.yaml
modes: [paper, paper_feedback, mpc]
search:
  intent.admittance.damping_ns_per_m: {type: log, low: 40.0, high: 300.0}
  intent.force_map.force_max_n: {type: float, low: 40.0, high: 160.0}
  corrector.paper.k1: {type: float, low: 0.2, high: 1.0}
  corrector.mpc.k1: {type: float, low: 0.2, high: 1.0}
objective:
  minimize: {force_rms_n: 0.05, track_rms_m: 10.0, jerk_rms_mps3: 0.1}
constraints:
  - limit_violation_ticks == 0
  - safety_stops == 0
n_trials: 24
sampler: {kind: tpe, n_startup_trials: 8, multivariate: true}
seed: 0
include_base: true
