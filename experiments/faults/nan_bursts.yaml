# Fault scenario (issue 8). 5% of IMU samples NaN, in bursts of 30 (150 ms > the 100 ms sample timeout): reduced speed while the estimate is blind.
# Each runs in both modes (tests/test_faults.py); `expect` states what must hold.
name: fault_nan_bursts
description: "5% of IMU samples NaN, in bursts of 30 (150 ms > the 100 ms sample timeout): reduced speed while the estimate is blind."
seed: 26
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
  fault_burst_fraction: 0.05
  fault_burst_samples: 30
  fault_burst_kind: nan
expect:
  reasons_required: [estimator_fault]
  safety_stops: [0, 0]   # with this seed two separate bursts: each fault clears, no stop
  reasons_forbidden: [watchdog, solver_fault, force_transient, force_quasi_static]
