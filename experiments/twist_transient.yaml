# A short twist of the torso while the robot steps: it must not rotate the robot.
name: twist_transient
description: A 0.3 s, 6 N m twist during CCL; the heading stays within 2 deg of the desired.
seed: 4
reference:
  routine:
    - {step: CCL, duration_s: 6.0}
human:
  windows:
    - {start_s: 2.5, duration_s: 0.3, ramp_s: 0.05, magnitude_n: 0.0, torque_nm: 6.0}
expect:
  max_heading_error_rad: "2 deg"
