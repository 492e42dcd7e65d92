"""Fuzzing (hypothesis): random configs, sensor streams and human forces through the whole loop.

The property: whatever the configuration (within the schema), the IMU stream (NaN, +-inf, huge
values, dropouts, bursts, gaps, jitter, saturation, bias steps), the person's force profile and the
corrector's faults, no command to the drive is non-finite and no commanded wheel speed or wheel
acceleration exceeds the drive's limit. Over all examples at least 10,000 closed-loop ticks run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import simulate
from dancempc.config import DriveConfig, SafetyConfig
from dancempc.errors import DivergenceError
from dancempc.robot.drive import Drive
from dancempc.robot.linear import GRAVITY_MPS2
from dancempc.safety import SafetyInput, SafetySupervisor

TOL = 1e-9
TICKS_PER_EXAMPLE = 250
LOOP_EXAMPLES = 45
"""45 x 250 = 11,250 closed-loop ticks, less what the pushes the springs cannot hold diverge."""
TICKS: list[int] = []
"""Closed-loop ticks run by :func:`test_whole_loop_fuzz` (summed by the next test)."""


def floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def windows(draw: Any) -> dict[str, Any]:
    duration = draw(floats(0.02, 2.0))
    angle = draw(floats(-math.pi, math.pi))
    return {
        "start_s": draw(floats(0.0, 5.0)),
        "duration_s": duration,
        "ramp_s": draw(floats(0.0, 0.5)) * duration,
        "magnitude_n": draw(st.sampled_from([0.0, 5.0, 30.0, 120.0, 300.0, 600.0])),
        "direction": [math.cos(angle), math.sin(angle)],
        "torque_nm": draw(floats(-20.0, 20.0)),
    }


@st.composite
def experiments(draw: Any) -> cfg.ExperimentConfig:
    control = draw(st.sampled_from([25.0, 50.0]))
    imu_rate = control * draw(st.sampled_from([1, 2]))
    plant_rate = imu_rate * draw(st.sampled_from([1, 2]))  # low rates: 10,000 ticks stay fast
    mode = draw(st.sampled_from(["paper"] * 5 + ["mpc"]))
    inject = draw(
        st.none()
        | st.fixed_dictionaries(
            {
                "status": st.sampled_from(
                    [
                        "primal_infeasible",
                        "dual_infeasible",
                        "max_iter",
                        "time_limit",
                        "nonfinite",
                        "late",
                    ]
                ),
                "start_s": floats(0.0, 4.0),
                "duration_s": floats(0.01, 2.0),
            }
        )
    )
    speed, yaw = draw(floats(0.1, 2.0)), draw(floats(0.2, 4.0))
    data = {
        "name": "fuzz",
        "seed": draw(st.integers(0, 2**31 - 1)),
        "duration_s": TICKS_PER_EXAMPLE / control,
        "control": {"rate_hz": control},
        "plant": {"kind": "linear", "rate_hz": plant_rate},
        "drive": {
            "kind": draw(st.sampled_from(["omni3", "mecanum4", "differential"])),
            "wheel_radius_m": draw(floats(0.03, 0.1)),
            "wheel_speed_limit_radps": draw(floats(2.0, 30.0)),
            "wheel_accel_limit_radps2": draw(floats(2.0, 60.0)),
            "motor_time_constant_s": draw(floats(0.0, 0.08)),
        },
        "imu": {
            "rate_hz": imu_rate,
            "dropout_probability": draw(floats(0.0, 0.5)),
            "timestamp_jitter_s": draw(floats(0.0, 0.5)) / imu_rate,
            "nan_probability": draw(floats(0.0, 0.3)),
            "fault_garbage_fraction": draw(floats(0.0, 0.3)),
            "fault_burst_fraction": draw(floats(0.0, 0.3)),
            "fault_burst_samples": draw(st.integers(1, 60)),
            "fault_burst_kind": draw(st.sampled_from(["nan", "drop"])),
            "fault_bias_step_radps": draw(st.tuples(*[floats(-1.0, 1.0)] * 3)),
            "fault_bias_step_s": draw(floats(0.0, 5.0)),
            "fault_saturation_start_s": draw(st.none() | floats(0.0, 5.0)),
            "fault_saturation_duration_s": draw(floats(0.0, 1.0)),
        },
        "estimator": {"calibration_samples": 20},
        "intent": {"force_map": {"force_max_n": draw(floats(10.0, 2000.0))}},
        "reference": {
            "routine": [
                {
                    "step": draw(st.sampled_from(["CCL", "CCR"])),
                    "duration_s": draw(floats(2.0, 8.0)),
                }
            ],
        },
        "human": {"windows": draw(st.lists(windows(), max_size=4))},
        "corrector": {"mode": mode, "mpc": {"horizon": 5}},
        "solver": {"time_budget_s": 1.0},
        "safety": {
            "speed_limit_mps": speed,
            "yaw_rate_limit_radps": yaw,
            "reduced_speed_mps": draw(floats(0.05, 1.0)) * speed,
            "reduced_yaw_rate_radps": draw(floats(0.05, 1.0)) * yaw,
            "watchdog_s": draw(st.integers(1, 10)) / control,  # 1-10 ticks
            "solver_fault_s": draw(st.integers(0, 6)) / control,
            "transient_lookahead_s": draw(floats(0.0, 0.2)),
            "sample_timeout_s": draw(floats(0.02, 0.5)),
            "fault_hold_s": draw(floats(0.0, 1.0)),
            "fault_stop_s": draw(floats(0.1, 3.0)),
            "startup_reduced_s": draw(floats(0.0, 2.0)),
            "reduced_after_stop_s": draw(floats(0.0, 3.0)),
            "restart_hold_s": draw(floats(0.0, 2.0)),
            "inject": inject,
        },
    }
    return cfg.load_dict(data, source="fuzz")


def drive_commands_ok(run: Any) -> None:
    """No non-finite command; no commanded wheel speed or acceleration above its limit."""
    drive = Drive(run.config.drive)
    dt = run.config.dt_s
    cmd = np.column_stack([run["vx_cmd_mps"], run["vy_cmd_mps"], run["omega_cmd_radps"]])
    assert np.all(np.isfinite(cmd)), "a non-finite command reached the drive"
    wheel = np.array(
        [drive.jacobian_world(th) @ c for th, c in zip(run["theta_rad"], cmd, strict=True)]
    )
    assert np.all(np.isfinite(wheel))
    assert np.max(np.abs(wheel)) <= drive.wheel_speed_limit_radps * (1 + TOL)
    delta = np.diff(np.vstack([np.zeros(drive.n_wheels), wheel]), axis=0)
    assert np.max(np.abs(delta)) <= drive.wheel_accel_limit_radps2 * dt * (1 + TOL)
    assert np.max(run["wheel_speed_ratio_max"]) <= 1 + TOL
    assert np.max(run["wheel_accel_ratio_max"]) <= 1 + TOL


def springs_hold(config: cfg.ExperimentConfig) -> bool:
    """Whether the linear plant's torso springs are sure to hold the drawn pushes.

    Per tilt axis the linear plant is ``I th'' + c th' + k_eff th = tau`` (``k_eff = k - m g l``)
    with ``|tau| <= h |F| + m l |a|``: the handle height ``h`` times the person's push (the
    largest norm of the summed windows at any moment) plus the base's inertial torque, ``a``
    bounded by twice the wheels' acceleration limit times their radius plus the centripetal
    ``v_max omega_max`` of the supervisor's limits. For any input bounded by ``tau_max`` the tilt
    stays within ``tau_max`` times the L1 norm of the impulse response, ``coth(pi zeta / (2
    sqrt(1 - zeta^2))) / k_eff`` (underdamped; ``1 / k_eff`` otherwise). Within the divergence
    detector's tilt the plant cannot diverge; beyond it (two 600 N pushes at once) the springs
    may give way, and a :class:`DivergenceError` is the physics, not a bug (found by ``make
    fuzz``: 2 x 600 N at t = 0 tilted the torso past 1 rad).
    """
    lin = config.plant.linear
    windows = config.human.windows
    times = [w.start_s for w in windows]
    peak = 0.0
    for t in times:
        total = np.zeros(2)
        for w in windows:
            if w.start_s <= t < w.start_s + w.duration_s:
                total += w.magnitude_n * np.asarray(w.direction, dtype=float)
        peak = max(peak, float(np.linalg.norm(total)))
    ml = lin.torso_mass_kg * lin.com_height_m
    drive, safety = config.drive, config.safety
    accel = 2.0 * drive.wheel_accel_limit_radps2 * drive.wheel_radius_m
    accel += safety.speed_limit_mps * safety.yaw_rate_limit_radps
    tau_max = lin.handle_height_m * peak + ml * accel
    for axis in (0, 1):
        k_eff = lin.stiffness_nm_per_rad[axis] - ml * GRAVITY_MPS2
        zeta = lin.damping_nms_per_rad[axis] / (2.0 * math.sqrt(k_eff * lin.inertia_kgm2[axis]))
        gain = 1.0 / k_eff
        if zeta < 1.0:
            gain /= math.tanh(math.pi * zeta / (2.0 * math.sqrt(1.0 - zeta * zeta)))
        if tau_max * gain >= safety.detectors.divergence_max_tilt_rad:
            return False
    return True


def test_springs_hold_is_a_true_bound_and_flags_the_push_that_diverged():
    """The push ``make fuzz`` found (2 x 600 N at once) is beyond what the springs hold; one
    300 N push on a slow drive is within it. And the bound is a bound: a static push at the
    bound's force tilts the linear plant's torso by less than the detector's tilt (the static
    tilt ``h F / k_eff`` is below the L1 bound)."""
    base = {
        "name": "hold",
        "duration_s": 1.0,
        "reference": {"routine": [{"step": "CCL", "duration_s": 2.0}]},
        "plant": {"kind": "linear"},
        "drive": {"wheel_accel_limit_radps2": 2.0, "wheel_radius_m": 0.05},
        "safety": {"speed_limit_mps": 0.5, "yaw_rate_limit_radps": 1.0},
    }
    push = {"start_s": 0.0, "duration_s": 1.0, "magnitude_n": 600.0, "direction": [1.0, 0.0]}
    two = cfg.load_dict({**base, "human": {"windows": [push, push]}}, source="t")
    one = cfg.load_dict(
        {**base, "human": {"windows": [{**push, "magnitude_n": 300.0}]}}, source="t"
    )
    assert not springs_hold(two)
    assert springs_hold(one)
    lin = one.plant.linear
    k_eff = lin.stiffness_nm_per_rad[1] - lin.torso_mass_kg * lin.com_height_m * GRAVITY_MPS2
    assert lin.handle_height_m * 600.0 / k_eff < 1.0  # static: a single push never tips it


@settings(
    max_examples=LOOP_EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(experiments())
def test_whole_loop_fuzz(config):
    """Random config, sensor faults, forces and solver faults: every drive command is finite
    and within the wheel speed and acceleration limits. The plant diverges only under pushes
    its springs are not sure to hold (:func:`springs_hold`)."""
    if springs_hold(config):
        run = simulate.run(config)
    else:
        try:
            run = simulate.run(config)
        except DivergenceError as diverged:  # the ticks before it ran
            TICKS.append(int(round(diverged.t_s * config.control.rate_hz)))
            return
    assert len(run["t_s"]) == TICKS_PER_EXAMPLE
    drive_commands_ok(run)
    TICKS.append(len(run["t_s"]))


def test_at_least_10000_fuzzed_ticks():
    """The whole-loop fuzzing above covered at least 10,000 closed-loop ticks."""
    if not TICKS:  # run on its own
        test_whole_loop_fuzz()
    assert sum(TICKS) >= 10_000, sum(TICKS)


# -------------------------------------------------------------- the supervisor on its own

SPECIAL = np.array([0.0, 0.1, -0.3, 1.0, 5.0, -40.0, 1e6, -1e300, np.nan, np.inf, -np.inf])
STATUSES = ["none", "solved", "solved_inaccurate", "max_iter", "primal_infeasible", "error", ""]
FALLBACKS = ["", "", "shifted_plan", "brake"]


@settings(max_examples=30, deadline=None, derandomize=True, database=None)
@given(
    kind=st.sampled_from(["omni3", "mecanum4", "differential"]),
    seed=st.integers(0, 2**32 - 1),
    p_garbage=floats(0.0, 1.0),
    p_fail=floats(0.0, 1.0),
    p_sample=floats(0.0, 1.0),
)
def test_supervisor_output_is_always_finite_and_within_the_wheel_limits(
    kind, seed, p_garbage, p_fail, p_sample
):
    """Any sequence of commands (NaN, inf, huge), statuses, fallbacks, forces, headings, bias
    and tilt estimates and sample flags: the output is finite and within the wheel limits."""
    rng = np.random.default_rng(seed)
    drive = Drive(DriveConfig(kind=kind))
    dt = 0.02
    sup = SafetySupervisor(SafetyConfig(), drive, dt)
    prev = np.zeros(drive.n_wheels)
    n = 300

    def vec(size: int, scale: float) -> np.ndarray:
        smooth = rng.normal(0.0, scale, size)
        return np.where(rng.random(size) < p_garbage, rng.choice(SPECIAL, size), smooth)

    for k in range(n):
        for _ in range(rng.poisson(4.0 * p_sample)):
            sup.observe_sample(int(rng.choice([0, 0, 1, 2, 4, 16])))
        d = sup.step(
            SafetyInput(
                k * dt,
                float(rng.choice([0.0, 1.0, -2.5, 100.0, 1e9, rng.normal(0.0, 3.0)])),
                vec(3, 0.8),
                status=STATUSES[rng.integers(len(STATUSES))] if rng.random() < p_fail else "solved",
                fallback=FALLBACKS[rng.integers(len(FALLBACKS))] if rng.random() < p_fail else "",
                force_body=vec(3, 150.0),
                estimator_healthy=bool(rng.random() > 0.1 * p_fail),
                bias_radps=vec(2, 0.02) if rng.random() < 0.5 else None,
                torso_rad=vec(3, 0.1) if rng.random() < 0.5 else None,
            )
        )
        assert np.all(np.isfinite(d.cmd_world)) and np.all(np.isfinite(d.wheel_cmd_radps))
        assert np.max(np.abs(d.wheel_cmd_radps)) <= drive.wheel_speed_limit_radps * (1 + TOL)
        step = np.max(np.abs(d.wheel_cmd_radps - prev))
        assert step <= drive.wheel_accel_limit_radps2 * dt * (1 + TOL)
        prev = d.wheel_cmd_radps
