# The paper's per-axis Kalman filter tuned for BROAD-like handheld recordings (not the robot).
#   dancempc estimate LOG --estimator paper --config experiments/estimators/paper_broad.yaml
# Set by benchmarks/tune_paper_broad.py on the TUNE split only (BROAD trials 02 and 12; objective:
# inclination RMSE of the translation trial 12, scored by the worst of each grid point and its
# neighbours, so a flat optimum wins). Check-only trials: 05, 07, 14, 16 and every BROAD trial not
# in ../shared/ (results: docs/estimation.md, `benchmarks/estimate_broad.py`).
# Why not the robot's defaults: the robot's r_angle/q ratios trust the accelerometer faster (time
# constant ~3 s, to follow the torso's spring-borne tilt within a step), and per-axis gyro rates
# (the paper) are exact only for the robot's small torso tilts without yaw; a hand-held sensor turns
# about its vertical at up to ~100 deg/s while tilted by 20 deg, so this preset integrates the
# Euler-angle rates and corrects an order of magnitude more slowly.
estimator:
  kind: paper
  euler_rates: true
  q_angle: 1.0e-9
  q_gyro_bias: 1.0e-12
  r_angle: 0.03
