"""Descriptions of the configuration keys whose pydantic field carries none.

:func:`dancempc.config.config_reference` uses a field's own ``description`` first and this table
otherwise (``"<Model>.<field>"`` -> text), so every key of the generated reference is described; a
test fails if a key has neither or if an entry here names no field. New keys should carry their
description on the field itself.
"""

from __future__ import annotations

__all__ = ["FIELD_DOCS"]

FIELD_DOCS: dict[str, str] = {
    "ForceWindow.start_s": "music time the window starts [s]",
    "ForceWindow.duration_s": "length of the window, ramps included [s]",
    "ForceWindow.ramp_s": "linear ramp up at the start and down at the end [s]",
    "LeadingPartnerConfig.stiffness_n_per_m": "impedance: spring between their path and the "
    "handle [N/m]",
    "LeadingPartnerConfig.damping_ns_per_m": "impedance: damping of the handle's velocity "
    "relative to theirs [N s/m]",
    "LeadingPartnerConfig.force_limit_n": "most force they apply (the impedance force is "
    "clipped) [N]",
    "HumanConfig.kind": "scripted: force windows only; leading: a partner leading along their "
    "own path (plus any windows)",
    "DriveConfig.kind": "wheel layout: three omni wheels, four mecanum wheels or a differential "
    "drive",
    "DriveConfig.wheel_radius_m": "wheel radius [m]",
    "DriveConfig.wheel_speed_limit_radps": "largest wheel speed [rad/s]",
    "DriveConfig.wheel_accel_limit_radps2": "largest wheel acceleration [rad/s^2]",
    "DriveConfig.motor_time_constant_s": "first-order lag of each wheel's speed loop [s]",
    "LinearPlantConfig.torso_mass_kg": "torso mass above the waist joint [kg]",
    "LinearPlantConfig.stiffness_nm_per_rad": "waist springs roll, pitch, twist [N m/rad]",
    "LinearPlantConfig.damping_nms_per_rad": "waist dampers roll, pitch, twist [N m s/rad]",
    "PinocchioPlantConfig.urdf": "robot URDF; relative paths: next to the experiment, the "
    "working directory, then the copy shipped in the package",
    "PinocchioPlantConfig.params": "robot parameter YAML (springs, dampers, IMU and handle "
    "frames); resolved like urdf",
    "PinocchioPlantConfig.integrator": "time stepping of the plant: semi-implicit Euler or RK4",
    "PlantConfig.kind": "pinocchio: full rigid-body plant; linear: the fast per-axis torso model",
    "ImuConfig.gyro_noise_radps": "gyro white noise, std per sample [rad/s]",
    "ImuConfig.acc_noise_mps2": "accelerometer white noise, std per sample [m/s^2]",
    "ImuConfig.gyro_bias_radps": "constant gyro bias x, y, z [rad/s]",
    "ImuConfig.acc_bias_mps2": "constant accelerometer bias x, y, z [m/s^2]",
    "ImuConfig.gyro_bias_walk_radps_per_sqrt_s": "gyro bias random walk [rad/s/sqrt(s)]",
    "ImuConfig.dropout_probability": "chance that a sample is lost [-]",
    "ImuConfig.timestamp_jitter_s": "timestamps jitter uniformly by +-this [s]",
    "ImuConfig.nan_probability": "chance that a sample reads NaN [-]",
    "DeadbandConfig.roll_rad": "jitter threshold p of eq. (11), roll [rad]",
    "DeadbandConfig.pitch_rad": "jitter threshold q of eq. (11), pitch [rad]",
    "DeadbandConfig.twist_rad": "jitter threshold m of eq. (11), twist [rad]",
    "DeadbandConfig.mode": "zero: values inside the threshold become 0 (the paper); shrink: "
    "sign(x) (|x| - threshold), continuous",
    "ForceMapConfig.theta_c_rad": "characteristic angle th_c of eq. (12), roll and pitch [rad]",
    "ForceMapConfig.theta_c_twist_rad": "characteristic angle th_c of eq. (12), twist [rad]",
    "ForceMapConfig.theta_max_rad": "|th| is clipped to this before eq. (12) [rad]",
    "GateConfig.on_torque_nm": "twist torque that starts a dwell [N m]",
    "GateConfig.off_torque_nm": "twist torque below which it is released [N m]",
    "AdmittanceConfig.mass_kg": "virtual mass M of eq. (13), x and y [kg]",
    "AdmittanceConfig.damping_ns_per_m": "virtual damping D of eq. (13), x and y [N s/m]",
    "AdmittanceConfig.inertia_kgm2": "virtual inertia of eq. (13), twist [kg m^2]",
    "AdmittanceConfig.damping_nms_per_rad": "virtual damping of eq. (13), twist [N m s/rad]",
    "PaperConfig.k1": "eq. (8) blending: q = (1 - k1) q_desired + k1 q_human where the force "
    "is accepted [-]",
    "MpcConfig.k1": "the same blending of the velocity target the MPC tracks [-]",
    "MpcConfig.horizon": "prediction horizon N [control ticks]",
    "MpcConfig.w_position": "weight of |p - p_ref|^2 per stage [1/m^2]",
    "MpcConfig.w_heading": "weight of (theta - theta_ref)^2 per stage [1/rad^2]",
    "MpcConfig.w_velocity": "weight of |v - v_target|^2 per stage [s^2/m^2]",
    "MpcConfig.w_accel": "weight of the input |u|^2 (body acceleration) per stage",
    "MpcConfig.w_jerk": "weight of the input change |u_k - u_k-1|^2 per stage",
    "MpcConfig.w_tilt": "weight of the predicted self-motion torso tilt (needs torso_model)",
    "MpcConfig.w_terminal": "weight of the terminal position and heading error (terminal_cost "
    "weight)",
    "MpcConfig.yaw_rate_limit_radps": "yaw-rate limit of the prediction [rad/s]",
    "MpcConfig.use_reduced_speed": "use reduced_speed_mps instead of speed_limit_mps",
    "MpcConfig.torso_model": "predict the torso tilt the MPC's own accelerations cause "
    "(plant linearisation)",
    "CorrectorConfig.mode": "paper: eq. (8) + cumulative waypoint offset (15); mpc: the "
    "receding-horizon tracker",
    "OsqpSettings.eps_rel": "OSQP relative tolerance",
    "OsqpSettings.max_iter": "OSQP iteration limit",
    "OsqpSettings.rho": "OSQP ADMM step size (initial, if adaptive)",
    "OsqpSettings.adaptive_rho": "OSQP adapts rho",
    "OsqpSettings.polish": "OSQP solution polishing",
    "OsqpSettings.warm_start": "start from the previous tick's solution",
    "OsqpSettings.scaling": "OSQP Ruiz scaling iterations (0 = none)",
    "SolverConfig.backend": "QP solver: DAQP (default: the condensed QP, exact active set) or "
    "OSQP directly, or through CasADi's conic interface (docs/mpc.md, Backends)",
    "ExperimentConfig.name": "experiment name (letters, digits, _ . -); names the run folder",
    "ExperimentConfig.description": "free text",
    "ExperimentConfig.seed": "seed of every random stream (sensor noise, human); both modes of "
    "a comparison see the same draws",
}
