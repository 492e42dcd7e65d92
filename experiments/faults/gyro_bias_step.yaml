# Fault scenario (issue 8). A 0.2 rad/s gyro bias step on x and y at 0.6 s: the implausible bias / tilt estimate is a fault.
# Each runs in both modes (tests/test_faults.py); `expect` states what must hold.
name: fault_gyro_bias_step
description: "A 0.2 rad/s gyro bias step on x and y at 0.6 s: the implausible bias / tilt estimate is a fault."
seed: 24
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
  fault_bias_step_radps: [0.2, 0.2, 0.0]
  fault_bias_step_s: 0.6
expect:
  reasons_required: [estimator_fault]
  reasons_forbidden: [watchdog, solver_fault]
