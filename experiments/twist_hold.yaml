# A twist held for seconds (issue 11, item 3): while it is held the torso stays twisted, so the
# estimate must stay too (relative twist >= half its peak during the hold), and its release must
# never be read as a twist the other way (no accepted reverse twist). The old channel's 1 s leak
# failed both (tests/test_twist.py shows it).
name: twist_hold
description: A 4 N m twist held for 3 s during CCL, then released; no reverse twist is accepted.
seed: 11
reference:
  routine:
    - {step: CCL, duration_s: 8.0}
human:
  kind: scripted
  windows:
    - {start_s: 1.5, duration_s: 3.0, ramp_s: 0.2, magnitude_n: 0.0, torque_nm: 4.0}
expect:
  hold_fraction_min: 0.5     # relative twist during the hold >= this x its peak
  hold_settle_s: 0.5         # from the window's start: ramp and spring settling [s]
