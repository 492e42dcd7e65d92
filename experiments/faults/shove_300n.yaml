# Fault scenario (issue 8). A person shoves the robot hard from behind: 300 N, beyond
# ISO/TS 15066's transient limit (2 x 140 N). Each runs in both modes (tests/test_faults.py).
name: fault_shove_300n
description: "300 N shove from behind at 1.5 s for 0.6 s: the supervisor stops the robot, which never moves toward the person."
seed: 26
duration_s: 3.0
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
expect:
  reasons_required: [force_transient]
  safety_stops: [1, 1]
  stop_within_s: 0.2          # zero wheel command, base at rest, 0.2 s after the estimate > 280 N
  never_toward_person: true   # base velocity along the push >= 0 from the shove on
  reasons_forbidden: [watchdog, solver_fault]
