# The paper's second experiment: a person pulls the robot back while it dances a
# Closed Change Right (the mirror image of CCL, 6 s).
name: ccr_pull
description: Pull from the front during CCR (Liu et al. 2016, Fig. 2-4, "pull").
seed: 2
reference:
  routine:
    - {step: CCR, duration_s: 6.0}
human:
  kind: scripted
  windows:
    - {start_s: 1.5, duration_s: 2.0, ramp_s: 0.3, magnitude_n: 30.0, direction: [-1.0, 0.0]}
corrector:
  paper: {k1: 0.6}
  mpc: {k1: 0.6}
