# The paper's first experiment: a person pushes the robot from behind while it dances a
# Closed Change Left (about 0.8 m forward, 0.6 m to the left, 6 s).
name: ccl_push
description: Push from behind during CCL (Liu et al. 2016, Fig. 2-4, "push").
seed: 1
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  kind: scripted
  windows:
    - {start_s: 1.5, duration_s: 2.0, ramp_s: 0.3, magnitude_n: 30.0, direction: [1.0, 0.0]}
corrector:
  paper: {k1: 0.6}
  mpc: {k1: 0.6}
