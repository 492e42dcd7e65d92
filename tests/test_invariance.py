"""Invariance (issue 11): a rigid motion of the world and a left-right mirror change no metric.

Property tests (hypothesis) over the start heading and translation, both modes, the linear plant
for most and a smaller set on the Pinocchio plant; mirror tests over the scenario library where a
mirror is defined (:func:`dancempc.symmetry.mirror_defined`).

Tolerances. The moved experiment differs from the original only by the rounding of one rotation
(the start pose, ~1e-16 relative); the IMU noise is drawn in the sensor frame, so it is
bit-identical. Continuous metrics must agree to ``RTOL`` relative plus ``ATOL`` absolute: far
above that rounding even after the loop amplifies it (a QP solve to OSQP's tolerance is
deterministic for the same data) and far below any physical effect (the frame bug this guards
against changed ``track_rms_m`` by a factor of 3). Counts (ticks, stops) must be equal. Timing
metrics (``MetricSpec.timing``) are not compared: the suite's fake clock makes every solve 0 s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dancempc import metrics, simulate
from dancempc.config import ExperimentConfig
from dancempc.errors import ConfigError
from dancempc.symmetry import (
    MIRROR_STEPS,
    SymmetryError,
    mirror_defined,
    mirrored,
    moved,
    noise_free,
)
from tests.conftest import EXPERIMENTS, experiment

RTOL = 1e-6
"""Relative tolerance of a continuous metric under a rigid motion or a mirror."""
ATOL = 1e-9
"""Absolute tolerance [the metric's unit] (metrics that are 0 in one frame)."""

COMPARED = [m.name for m in metrics.METRICS if not m.timing]
"""Every metric except the wall-clock ones."""

_SETTINGS = settings(
    max_examples=3,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def _metrics(config: ExperimentConfig) -> dict[str, Any]:
    return metrics.compute(simulate.run(config))


def _assert_same_metrics(a: dict[str, Any], b: dict[str, Any], what: str) -> None:
    for name in COMPARED:
        x, y = a[name], b[name]
        if x is None or y is None:
            assert x is None and y is None, f"{what}: {name} {x!r} vs {y!r}"
        elif isinstance(x, int) and isinstance(y, int):
            assert x == y, f"{what}: {name} {x} vs {y}"
        else:
            assert y == pytest.approx(x, rel=RTOL, abs=ATOL), f"{what}: {name} {x!r} vs {y!r}"


def _short(name: str, duration_s: float, **updates: Any) -> ExperimentConfig:
    return experiment(name, duration_s=duration_s, **updates)


# ----------------------------------------------------------------------------- the helpers


def test_moved_composes_the_start_pose_and_rotates_world_vectors():
    """``moved`` turns the start pose about the origin then translates; partner offset turns."""
    base = experiment(
        "leading_partner",
        **{"reference.start_pose": (1.0, 0.0, 0.2), "human.leading.offset_m": (0.3, 0.0)},
    )
    out = moved(base, 2.0, -1.0, math.pi / 2)
    np.testing.assert_allclose(out.reference.start_pose, (2.0, 0.0, 0.2 + math.pi / 2), atol=1e-15)
    assert out.human.leading is not None
    np.testing.assert_allclose(out.human.leading.offset_m, (0.0, 0.3), atol=1e-15)


def test_moved_floor_only_by_right_angles():
    """An axis-aligned floor moves with a quarter turn and refuses any other."""
    base = experiment("ccl_push", **{"corrector.mpc.floor": (-1.0, 2.0, -0.5, 1.0)})
    turned = moved(base, 10.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(turned.corrector.mpc.floor, (9.0, 10.5, -1.0, 2.0), atol=1e-12)
    with pytest.raises(SymmetryError, match="multiple of 90 deg"):
        moved(base, 0.0, 0.0, 0.3)


def test_mirrored_twice_is_the_identity_and_flips_what_it_should():
    base = experiment(
        "ccl_push",
        **{"imu.gyro_bias_radps": (0.003, -0.002, 0.001), "reference.start_pose": (1, 2, 0.5)},
    )
    once = mirrored(base)
    assert [s.step for s in once.reference.routine] == ["CCR"]
    assert once.reference.start_pose == (1.0, -2.0, -0.5)
    assert once.imu.gyro_bias_radps == (-0.003, -0.002, -0.001)
    assert mirrored(once).model_dump(exclude={"base_dir"}) == base.model_dump(exclude={"base_dir"})


def test_mirror_refuses_a_step_without_a_mirror():
    base = experiment("ccl_push", **{"reference.routine": [{"step": "WHISK", "duration_s": 2.0}]})
    assert mirror_defined(base) is not None
    with pytest.raises(SymmetryError, match="WHISK"):
        mirrored(base)


# ---------------------------------------------------------------------- rigid motion: linear

_LINEAR = {"plant.kind": "linear"}


@pytest.fixture(scope="module")
def linear_base() -> dict[tuple[str, str], dict[str, Any]]:
    """Metrics at the origin, heading 0, of the scenarios the properties move."""
    out = {}
    for name, duration in (("ccl_push", 3.0), ("leading_partner", 3.0)):
        for mode in ("paper", "mpc"):
            config = _short(name, duration, **_LINEAR, **{"corrector.mode": mode})
            out[(name, mode)] = (config, _metrics(config))
    turns = _short(
        "ccl_push", 4.0, **_LINEAR, **{"corrector.mode": "mpc", "reference.routine": _TURNS}
    )
    out[("turns", "mpc")] = (turns, _metrics(turns))
    return out


_TURNS = [{"step": "NT", "duration_s": 2.0}, {"step": "RT", "duration_s": 2.0}]
"""A routine that turns (-90 deg then back) under the push of ccl_push: heading != 0 throughout."""


@_SETTINGS
@given(
    heading=st.floats(-math.pi, math.pi),
    dx=st.floats(-20.0, 20.0),
    dy=st.floats(-20.0, 20.0),
    mode=st.sampled_from(["paper", "mpc"]),
)
def test_ccl_push_metrics_invariant_under_a_rigid_motion(linear_base, heading, dx, dy, mode):
    """Every metric of ccl_push (push from behind) is unchanged when the world is moved."""
    config, base = linear_base[("ccl_push", mode)]
    _assert_same_metrics(base, _metrics(moved(config, dx, dy, heading)), f"{mode} {heading}")


@_SETTINGS
@given(heading=st.floats(-math.pi, math.pi), dx=st.floats(-5.0, 5.0))
def test_leading_partner_metrics_invariant_under_a_rigid_motion(linear_base, heading, dx):
    """The MPC following a leading partner (reactive human): every metric, any start pose."""
    config, base = linear_base[("leading_partner", "mpc")]
    _assert_same_metrics(base, _metrics(moved(config, dx, -dx, heading)), f"mpc {heading}")


@_SETTINGS
@given(heading=st.floats(-math.pi, math.pi), dy=st.floats(-5.0, 5.0))
def test_turning_routine_metrics_invariant_under_a_rigid_motion(linear_base, heading, dy):
    """Natural + reverse turn pushed from behind (the flags rotate with the robot): MPC mode."""
    config, base = linear_base[("turns", "mpc")]
    _assert_same_metrics(base, _metrics(moved(config, 1.0, dy, heading)), f"turns {heading}")


def test_quarter_turn_of_the_issue_report():
    """The case reported in issue 11: ccl_push started at theta = 90 deg, MPC mode."""
    config = _short("ccl_push", 4.0, **_LINEAR, **{"corrector.mode": "mpc"})
    a, b = _metrics(config), _metrics(moved(config, 0.0, 0.0, math.pi / 2))
    _assert_same_metrics(a, b, "mpc quarter turn")
    assert a["compliance_m_per_ns"] == pytest.approx(b["compliance_m_per_ns"], rel=RTOL)


# -------------------------------------------------------------------- rigid motion: Pinocchio


@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_pinocchio_metrics_invariant_under_a_rigid_motion(mode):
    """The Pinocchio plant (floating base, IMU frame): one turn and translation per mode."""
    config = _short("ccl_push", 2.5, **{"corrector.mode": mode})
    _assert_same_metrics(
        _metrics(config), _metrics(moved(config, -3.0, 4.0, 2.4)), f"pinocchio {mode}"
    )


# ------------------------------------------------------------------------------------ mirror

_MIRROR = {"plant.kind": "linear", "drive.kind": "mecanum4"}
"""Mirror tests run on a left-right symmetric drive (omni3's is not: module docstring)."""


def _library() -> list[str]:
    """The scenarios of ``experiments/`` whose routine has a mirror (not ``long_routine``: its
    WHISK and CHASSE have no mirror image in the step library)."""
    names = []
    for path in sorted(EXPERIMENTS.glob("*.yaml")):
        try:
            config = experiment(path.stem)
        except ConfigError:  # not an experiment (tune_mpc.yaml is a tuning spec)
            continue
        if mirror_defined(config) is None:
            names.append(path.stem)
    return names


def test_the_library_has_mirrors():
    """The mirror tests below really cover the paper's experiments and the leading partner."""
    assert {"ccl_push", "ccr_pull", "leading_partner", "twist_transient"} <= set(_library())
    assert set(MIRROR_STEPS) >= {"CCL", "CCR"}


@pytest.mark.parametrize("name", _library())
@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_library_mirror_gives_the_same_metrics(name, mode):
    """Each scenario and its mirror image (noise off, symmetric drive), both modes."""
    config = noise_free(_short(name, 2.5), **_MIRROR, **{"corrector.mode": mode})
    _assert_same_metrics(_metrics(config), _metrics(mirrored(config)), f"{name} {mode}")


@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_ccl_push_from_the_left_vs_its_mirror(mode):
    """CCL with a push from the left (force to the right) vs CCR with a push from the right."""
    config = noise_free(
        _short(
            "ccl_push",
            3.5,
            **{
                "human.windows": [
                    {
                        "start_s": 1.0,
                        "duration_s": 2.0,
                        "ramp_s": 0.3,
                        "magnitude_n": 24.0,
                        "direction": (0.0, -1.0),
                    }
                ]
            },
        ),
        **_MIRROR,
        **{"corrector.mode": mode},
    )
    a, b = _metrics(config), _metrics(mirrored(config))
    _assert_same_metrics(a, b, f"left push {mode}")
    assert a["force_rms_n"] > 5.0  # the push is really there


# ------------------------------------------------------------- a population (distributions)

_TWISTING = {"human.windows.0.torque_nm": {"dist": "normal", "mean": 1.0, "std": 2.0, "low": -4.0}}
"""population/ccl_push with a drawn torque too (its direction's angle is drawn already)."""


def _population(**updates: Any) -> ExperimentConfig:
    return experiment("population/ccl_push", duration_s=3.0, **updates)


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_mirror_of_a_population_mirrors_each_seeds_person(seed):
    """Seed by seed, the mirror's drawn person is the mirror of the original's: the push's
    direction with y negated and the torque negated, bit for bit, the rest unchanged. Before,
    the mirror drew the same direction angle and torque as the original (the distributions kept
    their sign), so a population's mirror was a different population, person by person."""
    from dancempc import variability

    config = _population(**_TWISTING)
    mirror = mirrored(config)
    a, b = variability.resolve(config, seed), variability.resolve(mirror, seed)
    wa, wb = a.human.windows[0], b.human.windows[0]
    assert wb.direction == (wa.direction[0], -wa.direction[1])
    assert wb.torque_nm == -wa.torque_nm
    assert (wb.start_s, wb.duration_s, wb.magnitude_n) == (
        wa.start_s,
        wa.duration_s,
        wa.magnitude_n,
    )
    assert mirrored(mirror).variability == config.variability


@pytest.mark.parametrize("seed", [9901, 9902])
def test_population_mirror_gives_the_same_metrics_per_seed(seed):
    """A drawn person (push direction and torque drawn) and the mirror image of that person:
    the same metrics (noise off, symmetric drive, paper mode). Check-only seeds 9901, 9902.
    With a torque the base turns while pushed: before the estimator subtracted the base's yaw
    acceleration from the specific force's z, this failed by ~4e-4 relative (effort_j)."""
    config = noise_free(
        _population(seed=seed, **_TWISTING), **_MIRROR, **{"corrector.mode": "paper"}
    )
    a, b = _metrics(config), _metrics(mirrored(config))
    _assert_same_metrics(a, b, f"population seed {seed}")
    assert a["force_rms_n"] > 5.0  # the drawn push is really there


# ----------------------------------------------------------------- partner scenarios (issue 19)

_PARTNERS = EXPERIMENTS / "partners"


def _partner(name: str, **updates: Any) -> ExperimentConfig:
    from dancempc import config as cfg

    return cfg.load(_PARTNERS / f"{name}.yaml").with_updates({"duration_s": 4.0, **updates})


@pytest.mark.parametrize("name", ["default", "late", "stiff"])
@pytest.mark.parametrize("mode", ["paper", "paper_feedback", "mpc"])
def test_partner_scenario_mirror_gives_the_same_metrics(name, mode):
    """A leading partner (impedance estimate, energy tank, phase) and its mirror image, every
    mode, the default backend: the same metrics (noise off, symmetric drive). With osqp the
    soft QP's ADMM-only ticks made late and stiff (MPC) differ by ~1e-6 relative, over RTOL;
    daqp (the default) is exact on every tick."""
    config = noise_free(_partner(name), **_MIRROR, **{"corrector.mode": mode})
    assert mirror_defined(config) is None
    _assert_same_metrics(_metrics(config), _metrics(mirrored(config)), f"{name} {mode}")


_PARTNER_BASE: dict[str, dict[str, Any]] = {}


def _partner_base(mode: str) -> dict[str, Any]:
    """Metrics of partners/stiff at its own start pose (linear plant), once per mode."""
    if mode not in _PARTNER_BASE:
        _PARTNER_BASE[mode] = _metrics(_partner("stiff", **_LINEAR, **{"corrector.mode": mode}))
    return _PARTNER_BASE[mode]


@_SETTINGS
@given(
    heading=st.floats(-math.pi, math.pi),
    dx=st.floats(-10.0, 10.0),
    dy=st.floats(-10.0, 10.0),
    mode=st.sampled_from(["paper_feedback", "mpc"]),
)
def test_partner_scenario_metrics_invariant_under_a_rigid_motion(heading, dx, dy, mode):
    """partners/stiff (the stiffest partner, the braking reserve at work) moved anywhere: every
    metric unchanged (linear plant)."""
    config = _partner("stiff", **_LINEAR, **{"corrector.mode": mode})
    _assert_same_metrics(
        _partner_base(mode), _metrics(moved(config, dx, dy, heading)), f"stiff {mode}"
    )


@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_frozen_imu_scenario_invariant_under_a_rigid_motion(mode):
    """faults/stuck_imu moved and turned by 2.2 rad: the same metrics. The frozen-IMU detector
    measured the base's velocity change as the diagonal of its per-axis world ranges, so the
    turned run detected the freeze at another tick (paper: effort 4.40 vs 3.94 J)."""
    config = experiment("faults/stuck_imu", **{"corrector.mode": mode})
    _assert_same_metrics(
        _metrics(config), _metrics(moved(config, 3.0, -2.0, 2.2)), f"stuck_imu {mode}"
    )


def _faults_library() -> list[str]:
    return [
        f"faults/{path.stem}"
        for path in sorted((EXPERIMENTS / "faults").glob("*.yaml"))
        if mirror_defined(experiment(f"faults/{path.stem}")) is None
    ]


def test_a_saturation_fault_has_no_mirror():
    """Full-scale readings with one drawn sign per axis: mirroring the config would keep the
    signs (the mirror of faults/saturating_shove read roll, the human's y velocity and the
    accepted y force with the original's signs). mirror_defined says so."""
    why = mirror_defined(experiment("faults/saturating_shove"))
    assert why is not None and "fault_saturation_start_s" in why
    assert len(_faults_library()) == 11


@pytest.mark.parametrize("name", _faults_library())
@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_fault_scenario_mirror_gives_the_same_metrics(name, mode):
    """Every fault scenario with a mirror, and its mirror image (noise off, symmetric drive)."""
    config = noise_free(experiment(name), **_MIRROR, **{"corrector.mode": mode})
    _assert_same_metrics(_metrics(config), _metrics(mirrored(config)), f"{name} {mode}")
