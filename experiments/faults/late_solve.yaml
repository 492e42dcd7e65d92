# Fault scenario (issue 8). Two late solves (over solver.time_budget_s) at 1.5 s: the stale ticks drive the fallback, no stop.
# Each runs in both modes (tests/test_faults.py); `expect` states what must hold.
name: fault_late_solve
description: "Two late solves (over solver.time_budget_s) at 1.5 s: the stale ticks drive the fallback, no stop."
seed: 25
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
  inject: {status: late, start_s: 1.5, duration_s: 0.04, late_by_s: 0.01}
expect:
  reasons_required: [stale_command]
  safety_stops: [0, 0]
  reasons_forbidden: [watchdog, solver_fault]
