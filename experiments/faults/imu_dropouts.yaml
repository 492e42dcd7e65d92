# Fault scenario (issue 8). 10% of IMU samples dropped and 1 ms timestamp jitter: the estimator copes, no stop.
# Each runs in both modes (tests/test_faults.py); `expect` states what must hold.
name: fault_imu_dropouts
description: "10% of IMU samples dropped and 1 ms timestamp jitter: the estimator copes, no stop."
seed: 21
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
imu:
  dropout_probability: 0.1
  timestamp_jitter_s: 0.001
expect:
  safety_stops: [0, 0]
  reasons_forbidden: [estimator_stop, watchdog, solver_fault, force_transient, force_quasi_static]
