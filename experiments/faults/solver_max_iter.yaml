# Fault scenario (issue 8). OSQP status max_iter forced for 10 ticks from 1.5 s: bounded commands for 3 ticks, then a brake at the maximum deceleration.
# Each runs in both modes (tests/test_faults.py); `expect` states what must hold.
name: fault_solver_max_iter
description: "OSQP status max_iter forced for 10 ticks from 1.5 s: bounded commands for 3 ticks, then a brake at the maximum deceleration."
seed: 33
duration_s: 2.5
plant:
  kind: linear
  rate_hz: 200.0  # = the IMU rate: fast; the faults are the point here
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  windows:
    - {start_s: 0.8, duration_s: 1.2, ramp_s: 0.2, magnitude_n: 30.0, direction: [1.0, 0.0]}
corrector:
  mpc: {horizon: 10}  # short horizon: fault tests stay fast; the fallback logic is the same
solver:
  time_budget_s: 1.0  # deterministic under CPU load; the late-solve scenario forces lateness
safety:
  inject: {status: max_iter, start_s: 1.5, duration_s: 0.2}
expect:
  reasons_required: [solver_fault, stale_command, after_stop]
  safety_stops: [1, 1]
  solver_fault_brake_after_ticks: 3
  reasons_forbidden: [estimator_stop, force_transient, force_quasi_static]
