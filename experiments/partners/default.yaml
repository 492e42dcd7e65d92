# The default partner of experiments/leading_partner.yaml.
# Partner scenarios (issue 19): the same CCL + CCR as leading_partner, one partner each.
name: partner_default
description: "The leading_partner partner: 150 N/m, 40 N s/m, 25% larger, 0.3 s ahead."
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
  # w_heading: the force objective's QP carries w_position + w_force_position_max = 540 on the
  # position (13.5x the default 40); the heading keeps the default's ratio, 10 x 13.5
  mpc: {k1: 0.6, w_force: 0.008, w_heading: 135.0}
intent:
  admittance: {damping_ns_per_m: 60.0}
  following:
    enabled: true
    admittance_force: predicted
    damping_per_stiffness_s: 0.5
    impedance_estimator: kalman
    passivity_ports: split
    passivity_flow: measured
    observer_force: predicted
    observer_credit: sure
    force_uncertainty_n: 3.0
    force_error_bound: residual
    hand_error_fraction_max: 0.5
    hand_source: figure
    torque_uncertainty_nm: 0.0
    storage_max_j: 2.0
    phase_force: figure
    phase_preview_s: 0.3
    phase_rate_max: 0.5
    brake_reserve: true
    brake_stiffness_memory_s: 1.0
    brake_stiffness_sigmas: 1.5
    brake_impedance: figure
    startup_stiffness_n_per_m: 2500.0
    admittance_about: reference
    yield_speed_mps: 0.15
    stop_yield_speed_mps: 0.6
    stop_yield_damping_ns_per_m: 100.0
    stop_yield_accel_mps2: 1.0
safety:
  quasi_static_yield_speed_mps: 0.1
