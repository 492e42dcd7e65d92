# Fault scenario (issue 15). The IMU freezes at a plausible upright reading (exact repeats, as a
# hung driver does) at 1.0 s, and a person shoves the robot with 300 N at 1.5 s. The frozen
# sensor cannot see the shove; the stuck-sensor detector (dancempc/detectors.py) sees that the
# readings do not change while the base moves: reduced speed at once, then a stop (estimator_stop)
# because the force cannot be observed. Each runs in both modes (tests/test_faults.py).
name: fault_stuck_imu
description: "IMU frozen at 1.0 s during a 300 N shove at 1.5 s: detected within 0.35 s, reduced speed, then a stop."
seed: 27
duration_s: 3.5
plant:
  kind: linear
  rate_hz: 200.0  # = the IMU rate: fast; the faults are the point here
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  windows:
    - {start_s: 1.5, duration_s: 0.6, ramp_s: 0.05, magnitude_n: 300.0, direction: [1.0, 0.0]}
corrector:
  mpc: {horizon: 10}  # short horizon: fault tests stay fast; the fallback logic is the same
solver:
  time_budget_s: 1.0  # deterministic under CPU load
imu:
  fault_stuck_start_s: 1.0
  fault_stuck_duration_s: 2.5
expect:
  reasons_required: [estimator_fault, estimator_stop]
  reasons_forbidden: [watchdog, solver_fault]
  safety_stops: [1, 1]
  stuck_reduced_within_s: 0.35  # reduced speed (or a stop) within 0.35 s of the freeze ...
  stuck_stop_within_s: 1.4     # ... and a stop within fault_stop_s (1 s) after detection
