# A reactive partner who leads: they dance their own, larger figure slightly ahead of the music
# and pull the robot toward it through an impedance at the handle (stiffness and damping). The
# interaction force measures how well the robot follows a partner who leads.
name: leading_partner
description: A partner leading CCL + CCR on a 25% larger path, 0.3 s ahead of the music.
seed: 5
reference:
  routine:
    - {step: CCL, duration_s: 5.0}
    - {step: CCR, duration_s: 5.0}
human:
  kind: leading
  leading:
    stiffness_n_per_m: 150.0
    damping_ns_per_m: 40.0
    force_limit_n: 80.0
    scale: 1.25
    time_shift_s: 0.3
corrector:
  paper: {k1: 0.6}
  mpc: {k1: 0.6}
