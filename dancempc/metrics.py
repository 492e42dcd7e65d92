"""The comparison metrics (DESIGN section 7), one function each, and ``compute(run)``.

Every function takes plain arrays (one entry per control tick, period ``dt_s``) so it can be tested
on a hand-computed case. Forces are the true applied handle force (the interaction force), in the
body frame unless named ``_world``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dancempc import safety
from dancempc.floats import parabolic_peak
from dancempc.human import LeadingPartner

if TYPE_CHECKING:
    from dancempc.simulate import Run

__all__ = [
    "METRICS",
    "METRIC_NAMES",
    "FORCE_CONTACT_N",
    "MetricSpec",
    "README_END",
    "README_START",
    "SUMMARY_NAMES",
    "LIMIT_TOLERANCE",
    "beat_lags",
    "compliance",
    "compute",
    "effort",
    "force_peak",
    "force_rms",
    "impulse",
    "jerk_rms",
    "limit_violation_ticks",
    "metrics_reference",
    "partner_lag",
    "path_length",
    "port_energy_min",
    "solve_time_stats",
    "spec",
    "step_speeds",
    "track_final",
    "track_rms",
    "update_readme",
]

FORCE_CONTACT_N = 1.0
"""A handle force above this [N] counts as touched."""
LIMIT_TOLERANCE = 1e-6
"""A ratio to limit above ``1 + LIMIT_TOLERANCE`` is a violation."""
STANDING_STEP_M = 0.01
"""A step whose waypoints all lie within this [m] stands still (REST): see :func:`step_speeds`."""
PARTNER_MAX_LAG_S = 1.5
"""``partner_lag_s`` searches lags in +-this [s]."""


@dataclass(frozen=True)
class MetricSpec:
    """One metric of ``metrics.json``: its key, unit, meaning and which direction is better.

    The single source of truth for the comparison table, the tuning objectives and constraints and
    the README's metric table.
    """

    name: str
    unit: str
    description: str
    better: Literal["lower", "higher", "closer_to_zero", "none"]
    timing: bool = False
    """Measured on the wall clock: differs from run to run and machine to machine (not
    deterministic, not frame-invariant)."""
    summary: bool = False
    """Shown in the comparison table (``dancempc run|compare``)."""
    leading_only: bool = False
    """Defined only with a leading partner (``human.kind: leading``); null in other runs."""


METRICS: tuple[MetricSpec, ...] = (
    MetricSpec(
        "force_rms_n", "N", "RMS of the planar handle force magnitude", "lower", summary=True
    ),
    MetricSpec("force_peak_n", "N", "peak planar handle force magnitude", "lower", summary=True),
    MetricSpec(
        "impulse_ns",
        "N s",
        "impulse of the handle force magnitude, sum |F| dt",
        "lower",
        summary=True,
    ),
    MetricSpec("effort_j", "J", "human effort, sum |F . v_handle| dt", "lower", summary=True),
    MetricSpec(
        "track_rms_m", "m", "RMS distance to the music-timed desired path", "lower", summary=True
    ),
    MetricSpec(
        "track_rms_untouched_m", "m", "RMS distance to the desired path while untouched", "lower"
    ),
    MetricSpec(
        "track_final_m",
        "m",
        "distance to the desired path at the end of the routine (the last tick if the run stops"
        " earlier)",
        "lower",
        summary=True,
    ),
    MetricSpec(
        "compliance_m_per_ns",
        "m/(N s)",
        "displacement yielded along the force per unit impulse (negative: the robot moved against"
        " the force relative to the music, e.g. slowed under a push from behind under eq. 8)",
        "none",
        summary=True,
    ),
    MetricSpec("wheel_speed_ratio_max", "1", "max wheel speed / its limit", "lower", summary=True),
    MetricSpec("accel_ratio_max", "1", "max wheel acceleration / its limit", "lower", summary=True),
    MetricSpec(
        "limit_violation_ticks",
        "ticks",
        "ticks over a wheel speed/accel limit",
        "lower",
        summary=True,
    ),
    MetricSpec(
        "demand_speed_ratio_max", "1", "max wheel-speed demand / limit, pre-safety", "lower"
    ),
    MetricSpec(
        "demand_accel_ratio_max", "1", "max wheel-accel demand / limit, pre-safety", "lower"
    ),
    MetricSpec(
        "demand_violation_ticks",
        "ticks",
        "ticks the corrector demanded over a limit",
        "lower",
        summary=True,
    ),
    MetricSpec("jerk_rms_mps3", "m/s^3", "RMS planar jerk of the base", "lower", summary=True),
    MetricSpec(
        "beat_lag_s",
        "s",
        "gap to the desired pose at the beat ending the last step / that step's mean path speed"
        " (a standing step: the routine's mean speed)",
        "lower",
        summary=True,
    ),
    MetricSpec("beat_lag_max_s", "s", "largest beat lag over all steps", "lower"),
    MetricSpec(
        "partner_lag_s",
        "s",
        "leading partner only (else null): the time shift that best aligns the robot's velocity"
        " with the partner's intended velocity (peak of their cross-correlation; > 0: behind)",
        "closer_to_zero",
        summary=True,
        leading_only=True,
    ),
    MetricSpec(
        "solve_time_median_s",
        "s",
        "median corrector solve time per tick, on solver.budget_clock (default: the solving "
        "thread's CPU time)",
        "lower",
        timing=True,
        summary=True,
    ),
    MetricSpec(
        "solve_time_p99_s",
        "s",
        "99th percentile corrector solve time (solver.budget_clock)",
        "lower",
        timing=True,
        summary=True,
    ),
    MetricSpec(
        "solve_time_max_s",
        "s",
        "largest corrector solve time (solver.budget_clock)",
        "lower",
        timing=True,
    ),
    MetricSpec(
        "fallbacks",
        "ticks",
        "ticks on the fallback command (solve failed or late)",
        "lower",
        summary=True,
    ),
    MetricSpec("safety_stops", "count", "times the safety supervisor stopped the robot", "lower"),
    MetricSpec(
        "safety_interventions",
        "count",
        "times the supervisor clipped, slowed or stopped",
        "lower",
        summary=True,
    ),
    MetricSpec(
        "port_energy_min_j",
        "J",
        "minimum over time of the energy the person has put into the robot through the handle, "
        "cumulative sum (F . v_handle + tau_z omega) dt (a passive robot keeps it >= -E0)",
        "higher",
    ),
    MetricSpec("wall_time_s", "s", "wall-clock time of the simulation", "lower", timing=True),
)
"""Every key of ``metrics.json``, in table order (the single source of truth)."""

METRIC_NAMES: tuple[str, ...] = tuple(m.name for m in METRICS)
"""The names of :data:`METRICS`, in order."""

SUMMARY_NAMES: tuple[str, ...] = tuple(m.name for m in METRICS if m.summary)
"""The metrics of the comparison table, in order."""

README_START = "<!-- metrics-reference:start -->"
README_END = "<!-- metrics-reference:end -->"
_BETTER = {"lower": "lower", "higher": "higher", "closer_to_zero": "closer to 0", "none": "-"}


def spec(name: str) -> MetricSpec:
    """The :class:`MetricSpec` of ``name``; ``KeyError`` naming the known metrics otherwise."""
    for m in METRICS:
        if m.name == name:
            return m
    raise KeyError(f"unknown metric {name!r}; known: {list(METRIC_NAMES)}")


def metrics_reference() -> str:
    """The README's table of every metric (markdown), generated from :data:`METRICS`."""
    rows = ["| metric | unit | better | what it measures |", "|---|---|---|---|"]
    for m in METRICS:
        note = " Measures the machine: not deterministic." if m.timing else ""
        text = m.description.replace("|", "\\|")  # a pipe would end the cell
        rows.append(f"| `{m.name}` | {m.unit} | {_BETTER[m.better]} | {text}.{note} |")
    return "\n".join(rows)


def update_readme(path: str | Path) -> bool:
    """Rewrite the metric table between the README's markers; True if it changed.

    Written to a temporary file and renamed (:func:`dancempc.docblock.replace_block`).
    """
    from dancempc.docblock import replace_block

    return replace_block(path, README_START, README_END, metrics_reference())


def _norm2(fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    return np.hypot(np.asarray(fx, dtype=float), np.asarray(fy, dtype=float))


def force_rms(fx: np.ndarray, fy: np.ndarray) -> float:
    """RMS of the planar handle force magnitude [N]."""
    f = _norm2(fx, fy)
    return float(np.sqrt(np.mean(f**2))) if f.size else 0.0


def force_peak(fx: np.ndarray, fy: np.ndarray) -> float:
    """Peak planar handle force magnitude [N]."""
    f = _norm2(fx, fy)
    return float(np.max(f)) if f.size else 0.0


def impulse(fx: np.ndarray, fy: np.ndarray, dt_s: float) -> float:
    """Impulse of the handle force magnitude, sum |F| dt [N s]."""
    return float(np.sum(_norm2(fx, fy)) * dt_s)


def effort(
    fx_world: np.ndarray,
    fy_world: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    dt_s: float,
) -> float:
    """Human effort: sum |F . v_handle| dt [J], with the handle moving with the base."""
    power = np.asarray(fx_world) * np.asarray(vx) + np.asarray(fy_world) * np.asarray(vy)
    return float(np.sum(np.abs(power)) * dt_s)


def track_rms(
    x: np.ndarray,
    y: np.ndarray,
    x_des: np.ndarray,
    y_des: np.ndarray,
    mask: np.ndarray | None = None,
) -> float:
    """RMS distance to the desired path [m], over the ticks in ``mask`` (default: all)."""
    d = _norm2(np.asarray(x) - np.asarray(x_des), np.asarray(y) - np.asarray(y_des))
    if mask is not None:
        d = d[np.asarray(mask, dtype=bool)]
    return float(np.sqrt(np.mean(d**2))) if d.size else 0.0


def track_final(
    x: np.ndarray,
    y: np.ndarray,
    x_des: np.ndarray,
    y_des: np.ndarray,
    t_s: np.ndarray | None = None,
    end_s: float | None = None,
) -> float:
    """Distance to the desired path at the end of the routine [m].

    At the tick nearest ``end_s`` (the routine's end; given with ``t_s``), else, or if the run
    stops earlier, at the last tick.
    """
    if len(x) == 0:
        return 0.0
    k = len(x) - 1
    if t_s is not None and end_s is not None:
        k = int(np.argmin(np.abs(np.asarray(t_s, dtype=float) - end_s)))
    return float(np.hypot(x[k] - x_des[k], y[k] - y_des[k]))


def compliance(
    dev_x: np.ndarray, dev_y: np.ndarray, fx_world: np.ndarray, fy_world: np.ndarray, dt_s: float
) -> float:
    """Displacement yielded along the force per unit impulse [m / (N s)].

    ``dev`` is the deviation from the desired path (actual - desired). Each tick where the force
    exceeds :data:`FORCE_CONTACT_N` contributes the change of deviation over the next tick projected
    on the force direction; the sum is divided by the impulse of those ticks.
    """
    dev = np.column_stack([dev_x, dev_y]).astype(float)
    f = np.column_stack([fx_world, fy_world]).astype(float)
    if len(dev) < 2:
        return 0.0
    mag = np.hypot(f[:-1, 0], f[:-1, 1])
    touched = mag > FORCE_CONTACT_N
    if not np.any(touched):
        return 0.0
    step = np.diff(dev, axis=0)
    along = np.sum(step[touched] * f[:-1][touched], axis=1) / mag[touched]
    return float(np.sum(along) / (np.sum(mag[touched]) * dt_s))


def port_energy_min(
    fx_world: np.ndarray,
    fy_world: np.ndarray,
    tz: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    omega: np.ndarray,
    dt_s: float,
) -> float:
    """Minimum over time of the cumulative energy the person put into the robot [J] (<= 0).

    ``E(t) = sum_{k <= t} (F_k . v_k + tau_k omega_k) dt`` with the handle moving with the base;
    the minimum includes ``E(0) = 0``. Negative values are energy the robot put into the person: a
    passive interaction port keeps it above minus the robot's initially stored energy.
    """
    power = (
        np.asarray(fx_world, dtype=float) * np.asarray(vx, dtype=float)
        + np.asarray(fy_world, dtype=float) * np.asarray(vy, dtype=float)
        + np.asarray(tz, dtype=float) * np.asarray(omega, dtype=float)
    )
    if power.size == 0:
        return 0.0
    return float(min(0.0, np.min(np.cumsum(power) * dt_s)))


def limit_violation_ticks(*ratios: np.ndarray) -> int:
    """Number of ticks where any ratio to its limit exceeds ``1 + LIMIT_TOLERANCE``."""
    over = np.zeros(len(ratios[0]), dtype=bool)
    for r in ratios:
        over |= np.asarray(r, dtype=float) > 1.0 + LIMIT_TOLERANCE
    return int(np.sum(over))


def jerk_rms(vx: np.ndarray, vy: np.ndarray, dt_s: float) -> float:
    """RMS of the base's planar jerk, from second differences of its velocity [m/s^3]."""
    if len(vx) < 3:
        return 0.0
    jx = np.diff(np.asarray(vx, dtype=float), 2) / dt_s**2
    jy = np.diff(np.asarray(vy, dtype=float), 2) / dt_s**2
    return float(np.sqrt(np.mean(jx**2 + jy**2)))


def beat_lags(
    t_s: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    x_des: np.ndarray,
    y_des: np.ndarray,
    step_end_times_s: np.ndarray,
    step_mean_speed_mps: np.ndarray,
) -> np.ndarray:
    """Time lag to the beat at the end of each step [s].

    At the beat that ends a step, the robot's distance to where the music wants it, divided by that
    step's mean speed: the time the robot needs at dance speed to make the gap up. Steps that end
    after the run are skipped.
    A step whose speed is not positive (no moving step in the routine) has no lag and is skipped.
    """
    lags = []
    t = np.asarray(t_s, dtype=float)
    for t_end, speed in zip(step_end_times_s, step_mean_speed_mps, strict=True):
        if len(t) == 0 or t_end > t[-1] + (t[1] - t[0] if len(t) > 1 else 0.0) + 1e-9:
            continue
        if not float(speed) > 0.0:
            continue
        k = int(np.argmin(np.abs(t - t_end)))
        gap = float(np.hypot(x[k] - x_des[k], y[k] - y_des[k]))
        lags.append(gap / float(speed))
    return np.asarray(lags)


def path_length(xy: np.ndarray) -> float:
    """Length of the planar polyline through the (M, 2) points [m]."""
    xy = np.asarray(xy, dtype=float)
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(xy) > 1 else 0.0


def step_speeds(reference: Any, samples_per_s: float = 1000.0) -> np.ndarray:
    """Mean path speed of each step of ``reference`` [m/s].

    Its path length along the spline (sampled at ``samples_per_s``) over its duration. A standing
    step (all its waypoints within :data:`STANDING_STEP_M` of each other, e.g. REST; the spline
    may still drift a little through it) gets the routine's mean speed over its moving steps, so
    its beat lag is the time the robot needs at dance speed to make the gap up (0 if no step
    moves: such a routine has no beat lag).
    """
    ends = np.asarray(reference.step_end_times_s, dtype=float)
    starts = np.concatenate([[0.0], ends[:-1]])
    times = np.asarray(reference.waypoint_times_s, dtype=float)
    points = np.asarray(reference.waypoints, dtype=float)[:, :2]
    lengths, moving = [], []
    for t0, t1 in zip(starts, ends, strict=True):
        n = max(2, int(math.ceil((t1 - t0) * samples_per_s)) + 1)
        lengths.append(path_length(np.asarray(reference.pose(np.linspace(t0, t1, n)))[:, :2]))
        inside = points[(times >= t0 - 1e-9) & (times <= t1 + 1e-9)]
        moving.append(float(np.max(np.hypot(*(inside - inside[0]).T))) >= STANDING_STEP_M)
    length, durations, walk = np.asarray(lengths), ends - starts, np.asarray(moving)
    dance_speed = float(np.sum(length[walk]) / np.sum(durations[walk])) if walk.any() else 0.0
    return np.where(walk, length / durations, dance_speed)


def partner_lag(
    v_robot: np.ndarray, v_partner: np.ndarray, dt_s: float, max_lag_s: float = PARTNER_MAX_LAG_S
) -> float:
    """The time shift [s] that best aligns the robot's planar velocity with the partner's.

    ``v_robot`` and ``v_partner`` are (n, 2) world-frame velocities, one row per tick. For each lag
    ``k`` ticks in ``+-max_lag_s`` the normalised cross-correlation
    ``C(k) = sum_i v_r[i] . v_p[i - k] / sqrt(sum |v_r|^2 sum |v_p|^2)`` (sums over the overlap);
    the lag is the peak, refined to a fraction of a tick by a parabola through the peak and its
    neighbours. Positive: the robot is behind the partner. Invariant under a rotation of the world
    (dot products) and under a scale of either signal (a partner on a larger path). NaN if either
    signal is zero.
    """
    a = np.asarray(v_robot, dtype=float)
    b = np.asarray(v_partner, dtype=float)
    n = len(a)
    kmax = min(int(round(max_lag_s / dt_s)), n - 2)
    if kmax < 1 or not (np.any(a) and np.any(b)):
        return math.nan
    lags = np.arange(-kmax, kmax + 1)
    corr = np.empty(len(lags))
    for j, k in enumerate(lags):
        ra = a[k:] if k >= 0 else a[: n + k]
        rb = b[: n - k] if k >= 0 else b[-k:]
        den = math.sqrt(float(np.sum(ra * ra)) * float(np.sum(rb * rb)))
        corr[j] = float(np.sum(ra * rb)) / den if den > 0.0 else -math.inf
    j, shift = parabolic_peak(corr)
    return float((lags[j] + shift) * dt_s)


def solve_time_stats(solve_time_s: np.ndarray) -> tuple[float, float, float]:
    """Median, 99th percentile and max of the per-tick solve time [s]."""
    s = np.asarray(solve_time_s, dtype=float)
    if s.size == 0:
        return 0.0, 0.0, 0.0
    return float(np.median(s)), float(np.percentile(s, 99)), float(np.max(s))


def compute(run: Run) -> dict[str, Any]:
    """All metrics of one run, keyed as in ``metrics.json``."""
    d = run.data
    dt = run.config.dt_s
    theta = d["theta_rad"]
    c, s = np.cos(theta), np.sin(theta)
    fxb, fyb = d["human_force_x_n"], d["human_force_y_n"]
    fxw, fyw = c * fxb - s * fyb, s * fxb + c * fyb
    untouched = _norm2(fxb, fyb) <= FORCE_CONTACT_N
    ref = run.reference
    lags = beat_lags(
        d["t_s"], d["x_m"], d["y_m"], d["x_des_m"], d["y_des_m"], ref.step_end_times_s,
        step_speeds(ref),
    )  # fmt: skip
    lead = None
    if run.config.human.kind == "leading" and run.config.human.leading is not None:
        partner = LeadingPartner(run.config.human.leading, ref, [])
        v_partner = np.array([partner.intended_velocity(t) for t in d["t_s"]]).reshape(-1, 2)
        v_robot = np.column_stack([d["vx_mps"], d["vy_mps"]])
        lag = partner_lag(v_robot, v_partner, dt)
        lead = None if math.isnan(lag) else lag
    median, p99, worst = solve_time_stats(d["solve_time_s"])
    fallbacks = int(np.sum(np.asarray([bool(f) for f in d["fallback"]], dtype=bool)))
    return {
        "force_rms_n": force_rms(fxb, fyb),
        "force_peak_n": force_peak(fxb, fyb),
        "impulse_ns": impulse(fxb, fyb, dt),
        "effort_j": effort(fxw, fyw, d["vx_mps"], d["vy_mps"], dt),
        "track_rms_m": track_rms(d["x_m"], d["y_m"], d["x_des_m"], d["y_des_m"]),
        "track_rms_untouched_m": track_rms(
            d["x_m"], d["y_m"], d["x_des_m"], d["y_des_m"], untouched
        ),
        "track_final_m": track_final(
            d["x_m"], d["y_m"], d["x_des_m"], d["y_des_m"], d["t_s"], ref.duration_s
        ),
        "compliance_m_per_ns": compliance(
            d["x_m"] - d["x_des_m"], d["y_m"] - d["y_des_m"], fxw, fyw, dt
        ),
        "wheel_speed_ratio_max": float(np.max(d["wheel_speed_ratio_max"], initial=0.0)),
        "accel_ratio_max": float(np.max(d["wheel_accel_ratio_max"], initial=0.0)),
        "limit_violation_ticks": limit_violation_ticks(
            d["wheel_speed_ratio_max"], d["wheel_accel_ratio_max"]
        ),
        "demand_speed_ratio_max": float(np.max(d["demand_speed_ratio_max"], initial=0.0)),
        "demand_accel_ratio_max": float(np.max(d["demand_accel_ratio_max"], initial=0.0)),
        "demand_violation_ticks": limit_violation_ticks(
            d["demand_speed_ratio_max"], d["demand_accel_ratio_max"]
        ),
        "jerk_rms_mps3": jerk_rms(d["vx_mps"], d["vy_mps"], dt),
        "beat_lag_s": float(lags[-1]) if lags.size else 0.0,
        "beat_lag_max_s": float(np.max(lags)) if lags.size else 0.0,
        "partner_lag_s": lead,
        "solve_time_median_s": median,
        "solve_time_p99_s": p99,
        "solve_time_max_s": worst,
        "fallbacks": fallbacks,
        "safety_stops": safety.stop_count(d.get("safety_state", ())),
        "safety_interventions": safety.intervention_count(d.get("safety_state", ())),
        "port_energy_min_j": port_energy_min(
            fxw, fyw, d["human_torque_z_nm"], d["vx_mps"], d["vy_mps"], d["omega_radps"], dt
        ),
        "wall_time_s": run.wall_time_s,
    }


if __name__ == "__main__":  # pragma: no cover - documentation helper
    import sys

    if len(sys.argv) > 2 and sys.argv[1] == "--readme":
        update_readme(sys.argv[2])
    else:
        sys.stdout.write(metrics_reference() + "\n")
