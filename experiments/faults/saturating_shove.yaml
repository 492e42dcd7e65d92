# Fault scenario (issue 8). Every IMU axis at full scale (+-16 g, +-2000 deg/s) for 200 ms from 1.0 s: fault at once, and a stop because the estimate stays implausible.
# Each runs in both modes (tests/test_faults.py); `expect` states what must hold.
name: fault_saturating_shove
description: "Every IMU axis at full scale (+-16 g, +-2000 deg/s) for 200 ms from 1.0 s: fault at once, and a stop because the estimate stays implausible."
seed: 23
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
  fault_saturation_start_s: 1.0
  fault_saturation_duration_s: 0.2
expect:
  reasons_required: [estimator_fault, estimator_stop]
  safety_stops: [1, 1]
  reduced_within_s: 0.02   # the first saturated sample puts the robot to reduced speed
  reasons_forbidden: [watchdog, solver_fault]
