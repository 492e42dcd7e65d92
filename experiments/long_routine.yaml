# Thirty seconds of waltz at 87 beats/min (3 beats a figure, about 2.07 s each): closed changes,
# natural and reverse turns, whisks and chasses, with two pushes and two pulls along the way.
name: long_routine
description: 14 waltz figures at 87 bpm (30 s) with pushes and pulls; MPC must finish on the beat.
seed: 6
duration_s: 30.0
reference:
  tempo_bpm: 87.0
  beats_per_step: 3.0
  routine:
    - {step: CCL, scale: 0.6}
    - {step: CCR, scale: 0.6}
    - {step: NT, scale: 0.8}
    - {step: RT, scale: 0.8}
    - {step: WHISK}
    - {step: CHASSE}
    - {step: CCL, scale: 0.6}
    - {step: CCR, scale: 0.6}
    - {step: NT, scale: 0.8}
    - {step: RT, scale: 0.8}
    - {step: CCL, scale: 0.6}
    - {step: CCR, scale: 0.6}
    - {step: WHISK}
    - {step: CHASSE}
human:
  windows:
    - {start_s: 3.0, duration_s: 1.5, ramp_s: 0.3, magnitude_n: 25.0, direction: [1.0, 0.0]}
    - {start_s: 8.0, duration_s: 1.5, ramp_s: 0.3, magnitude_n: 25.0, direction: [-1.0, 0.0]}
    - {start_s: 14.0, duration_s: 1.5, ramp_s: 0.3, magnitude_n: 25.0, direction: [0.0, 1.0]}
    - {start_s: 20.0, duration_s: 1.5, ramp_s: 0.3, magnitude_n: 25.0, direction: [-1.0, 0.0]}
expect:
  mpc_beat_lag_s: 0.1
  mpc_fallbacks: 0
