# A strong push from behind during a Closed Change Left: the paper's blend (k1 = 0.8) of a 60 N
# push asks the wheels for more speed and acceleration than they have (a light admittance,
# D = 60 N s/m, and wheels limited to 8 rad/s = 0.4 m/s at the rim); the MPC blends the same
# human velocity under the wheel limits. The safety supervisor is off so that the corrector's own
# commands reach the log (with it on, it would clip the paper's commands to the limits).
name: strong_push
description: 60 N push from behind during CCL, k1 = 0.8; paper mode exceeds the wheel limits.
seed: 3
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  kind: scripted
  windows:
    - {start_s: 1.5, duration_s: 2.0, ramp_s: 0.2, magnitude_n: 60.0, direction: [1.0, 0.0]}
drive:
  wheel_speed_limit_radps: 8.0
intent:
  admittance: {damping_ns_per_m: 60.0}
corrector:
  paper: {k1: 0.8}
  mpc: {k1: 0.8}
safety:
  enabled: false
expect:
  mpc_within_wheel_limits: true
  paper_exceeds_wheel_limits: true
