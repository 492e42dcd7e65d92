# A person taps the robot briefly while it stands still: state judgement must ignore it.
name: impulse_tap
description: A 0.1 s, 40 N tap from behind at rest; the robot must not move (< 5 mm).
seed: 3
reference:
  routine:
    - {step: REST, duration_s: 4.0}
human:
  windows:
    - {start_s: 1.0, duration_s: 0.1, ramp_s: 0.02, magnitude_n: 40.0, direction: [1.0, 0.0]}
expect:
  max_displacement_m: 0.005
