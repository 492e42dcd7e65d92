# Tune the MPC corrector on two scenarios scored together: the paper's push from behind
# (ccl_push) and a partner who leads on a larger path ahead of the music (leading_partner).
#
#   dancempc tune experiments/tune_mpc.yaml --workers 2          # runs/tune-tune_mpc/
#   dancempc tune experiments/tune_mpc.yaml --storage postgresql://USER:PW@HOST/DB   # many machines
#
# The objective is a weighted sum of metrics, each averaged over the two scenarios: the handle
# force a leading partner feels [N], the distance to the music-timed path [m] and the base's jerk
# [m/s^3] (weights chosen so that each term is about 0.2-2 at the defaults). Constraints must hold
# on both scenarios: no tick above a wheel limit, the solver's 99th-percentile time within the
# tick's time budget (solver.time_budget_s = 15 ms; a wall-clock metric, so it depends on the
# machine's load) and at most two fallback ticks. solver.osqp.eps_abs only matters when the
# sampled backend is osqp.
name: tune_mpc
description: MPC weights, horizon, recovery, admittance damping and QP solver on ccl_push + leading_partner.
experiments:
  - path: ccl_push.yaml
  - path: leading_partner.yaml
set:
  corrector.mode: mpc
search:
  corrector.mpc.k1: {type: float, low: 0.2, high: 1.0}
  corrector.mpc.horizon: {type: int, low: 10, high: 40, step: 5}
  corrector.mpc.w_position: {type: log, low: 5.0, high: 200.0}
  corrector.mpc.w_velocity: {type: log, low: 0.5, high: 40.0}
  corrector.mpc.w_accel: {type: log, low: 0.005, high: 0.5}
  corrector.mpc.recovery_time_constant_s: {type: float, low: 0.2, high: 3.0}
  intent.admittance.damping_ns_per_m: {type: log, low: 50.0, high: 400.0}
  solver.backend: {type: categorical, choices: [osqp, daqp]}
  solver.osqp.eps_abs: {type: log, low: 1.0e-4, high: 1.0e-2}
objective:
  minimize: {force_rms_n: 0.05, track_rms_m: 10.0, jerk_rms_mps3: 0.1}
constraints:
  - limit_violation_ticks == 0
  - solve_time_p99_s <= 0.015
  - fallbacks <= 2
n_trials: 40
sampler: {kind: tpe, n_startup_trials: 10, multivariate: true}
seed: 0
include_base: true
