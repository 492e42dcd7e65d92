"""The music-timed desired path: a step library, routine timing from the tempo, and a spline.

A step is a list of waypoints ``(x [m], y [m], theta [rad])`` in the step's own frame (x forward,
y left, starting at the origin facing +x). A routine chains steps: each one starts at the pose where
the previous ended, rotated into its heading. The waypoints of a step are evenly spaced in time over
its duration (``beats * 60 / tempo_bpm`` or ``duration_s``), and x(t), y(t), theta(t) are each one
cubic spline through all waypoints (eq. 9; parametrising by time gives the timing law directly),
clamped to zero velocity at the start and the end of the routine.
"""

from __future__ import annotations

import bisect
import logging
import math

import numpy as np
from scipy.linalg import solve_banded

from dancempc.config import ReferenceConfig
from dancempc.errors import ConfigError

__all__ = ["STEP_LIBRARY", "STEP_NAMES", "Reference", "build_reference"]

log = logging.getLogger(__name__)

_CCL = np.array(
    [
        [0.00, 0.00, 0.0],
        [0.30, 0.04, 0.0],
        [0.60, 0.22, 0.0],
        [0.76, 0.48, 0.0],
        [0.80, 0.60, 0.0],
    ]
)
_NATURAL_TURN = np.array(
    [
        [0.00, 0.00, 0.0],
        [0.30, -0.05, -0.35],
        [0.50, -0.25, -0.95],
        [0.55, -0.45, -1.571],
    ]
)
_WHISK = np.array([[0.0, 0.0, 0.0], [0.15, 0.20, 0.0], [0.25, 0.35, 0.0]])
_CHASSE = np.array([[0.0, 0.0, 0.0], [0.10, -0.20, 0.0], [0.20, -0.45, 0.0]])
_BACK = np.array([[0.0, 0.0, 0.0], [-0.25, 0.05, 0.0], [-0.45, 0.0, 0.0]])
_REST = np.zeros((2, 3))


def _mirror(points: np.ndarray) -> np.ndarray:
    out = points.copy()
    out[:, 1] *= -1.0
    out[:, 2] *= -1.0
    return out


STEP_LIBRARY: dict[str, np.ndarray] = {
    "CCL": _CCL,
    "CCR": _mirror(_CCL),
    "NT": _NATURAL_TURN,
    "RT": _mirror(_NATURAL_TURN),
    "WHISK": _WHISK,
    "CHASSE": _CHASSE,
    "BACK": _BACK,
    "REST": _REST,
}
"""Waypoints of each figure in its own frame: closed changes left/right (about 0.8 m forward,
0.6 m sideways, the paper's Fig. 4), natural and reverse quarter turns, whisk, chasse, back step,
and standing still (REST)."""

STEP_NAMES: dict[str, str] = {
    "CCL": "closed change left (the paper's Fig. 4)",
    "CCR": "closed change right (CCL mirrored)",
    "NT": "natural (right) quarter turn",
    "RT": "reverse (left) quarter turn (NT mirrored)",
    "WHISK": "whisk",
    "CHASSE": "chasse to the right",
    "BACK": "back step",
    "REST": "standing still",
}
"""What each :data:`STEP_LIBRARY` figure is (for the configuration reference)."""


def _compose(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.empty_like(local)
    out[:, 0] = pose[0] + c * local[:, 0] - s * local[:, 1]
    out[:, 1] = pose[1] + s * local[:, 0] + c * local[:, 1]
    out[:, 2] = pose[2] + local[:, 2]
    return out


class _PiecewiseCubic:
    """A piecewise polynomial in scipy's ``PPoly`` layout, evaluated with scipy's arithmetic.

    ``c[m, i, j]`` is the coefficient of ``(t - x[i])**(k - 1 - m)`` on interval ``i``, column
    ``j``. Evaluation follows scipy's ``PPoly`` bit for bit (``tests/test_reference.py`` checks it
    against scipy at tolerance 0): interval ``i`` with ``x[i] <= t < x[i + 1]`` (the first one
    before ``x[0]``, the last one from ``x[-1]`` on: extrapolated), then ``0 + sum_m c[k-1-m, i]
    * s**m`` in that order, the powers by repeated multiplication. Written here in NumPy so that
    a command does not import ``scipy.interpolate`` (most of a second: it imports scipy.optimize,
    scipy.special and scipy.fft).
    """

    def __init__(self, c: np.ndarray, x: np.ndarray) -> None:
        self.c = np.ascontiguousarray(c, dtype=float)
        self.x = np.ascontiguousarray(x, dtype=float)
        k = self.c.shape[0]
        # ascending powers, each (intervals, columns), for the array path's gathers
        self._ascending = [np.ascontiguousarray(self.c[k - 1 - m]) for m in range(k)]
        self._inner = np.ascontiguousarray(self.x[1:-1])
        self._left = np.ascontiguousarray(self.x[:-1])
        # per interval, the coefficients highest power first, as floats (the scalar path)
        self.table = [
            [[float(v) for v in self.c[m, i]] for m in range(k)] for i in range(self.c.shape[1])
        ]

    def derivative(self, nu: int = 1) -> _PiecewiseCubic:
        """The ``nu``-th derivative (``PPoly.derivative``: each power times a rising factorial)."""
        k = self.c.shape[0]
        c = self.c[: k - nu].copy()
        factor = np.array([math.prod(range(p, p + nu)) for p in range(k - nu, 0, -1)], float)
        c *= factor[:, None, None]
        return _PiecewiseCubic(c, self.x)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """Values at times of any shape: ``t.shape + (columns,)`` (``PPoly.__call__``)."""
        t = np.asarray(t, dtype=float)
        out = _evaluate(self._ascending, self, np.ascontiguousarray(t.ravel()))
        return out.reshape(t.shape + self.c.shape[2:])


def _evaluate(powers: list[np.ndarray], pp: _PiecewiseCubic, t: np.ndarray) -> np.ndarray:
    """``sum_m powers[m][i] * s**m`` at a 1-D float64 array of times (``PPoly._evaluate``).

    ``powers[m]`` holds the coefficients of ``s**m``, (intervals, columns): those of ``pp``, or
    of several polynomials on ``pp``'s breaks side by side; the result is (times, columns).
    The interval search (``searchsorted`` on the inner breaks) is scipy's: clamped to the first
    and last interval, a NaN in the last (giving NaN).
    """
    i = np.searchsorted(pp._inner, t, side="right")
    s = (t - pp._left.take(i))[:, None]
    out = powers[0].take(i, axis=0)
    out += 0.0
    z = s
    for m in range(1, len(powers)):
        out += powers[m].take(i, axis=0) * z
        if m + 1 < len(powers):
            z = z * s
    return out


def clamped_cubic_spline(x: np.ndarray, y: np.ndarray) -> _PiecewiseCubic:
    """The cubic spline through ``(x[i], y[i])`` with zero slope at both ends, by column.

    scipy's ``CubicSpline(x, y, axis=0, bc_type="clamped")``, the same arithmetic in the same
    order (its tridiagonal system for the knot slopes solved by the same LAPACK call), so the
    coefficients are its bytes.

    Raises
    ------
    ValueError
        Fewer than two knots, non-finite values, or times not strictly increasing.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape[0] < 2 or y.ndim != 2 or y.shape[0] != x.shape[0]:
        raise ValueError(f"need times (n >= 2,) and values (n, m), got {x.shape} and {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("spline knots must be finite")
    dx = np.diff(x)
    if np.any(dx <= 0):
        raise ValueError("spline knot times must be strictly increasing")
    n = x.shape[0]
    dxr = dx.reshape(dx.shape[0], 1)
    slope = np.diff(y, axis=0) / dxr
    # knot slopes: the tridiagonal system, banded storage (upper, diagonal, lower)
    A = np.zeros((3, n))
    b = np.empty(y.shape)
    A[1, 1:-1] = 2 * (dx[:-1] + dx[1:])
    A[0, 2:] = dx[:-1]
    A[-1, :-2] = dx[1:]
    b[1:-1] = 3 * (dxr[1:] * slope[:-1] + dxr[:-1] * slope[1:])
    A[1, 0] = 1
    A[0, 1] = 0
    b[0] = 0.0
    A[1, -1] = 1
    A[-1, -2] = 0
    b[-1] = 0.0
    s = solve_banded((1, 1), A, b, overwrite_ab=True, overwrite_b=True, check_finite=False)
    # the Hermite cubic of each interval from its end values and slopes
    t = (s[:-1] + s[1:] - 2 * slope) / dxr
    c = np.stack((t / dxr, (slope - s[:-1]) / dxr - t, s[:-1], y[:-1]))
    return _PiecewiseCubic(c, x)


def _sums(c: list[list[float]], s: float) -> tuple[float, float, float]:
    """``sum_m c[k-1-m] * s**m`` by column of one interval's coefficients ``c``.

    ``c`` has the highest power first (``k`` = 2..4); the sums are ``_evaluate``'s: from ``0.0``,
    the powers by repeated multiplication (``1.0 * s`` is ``s``), in ascending order.
    """
    k = len(c)
    if k == 4:  # the pose (cubic), written out
        (x3, y3, w3), (x2, y2, w2), (x1, y1, w1), (x0, y0, w0) = c
        s2 = s * s
        s3 = s2 * s
        return (
            0.0 + x0 + x1 * s + x2 * s2 + x3 * s3,
            0.0 + y0 + y1 * s + y2 * s2 + y3 * s3,
            0.0 + w0 + w1 * s + w2 * s2 + w3 * s3,
        )
    if k == 3:  # the velocity (quadratic)
        (x2, y2, w2), (x1, y1, w1), (x0, y0, w0) = c
        s2 = s * s
        return (
            0.0 + x0 + x1 * s + x2 * s2,
            0.0 + y0 + y1 * s + y2 * s2,
            0.0 + w0 + w1 * s + w2 * s2,
        )
    x0, y0, w0 = c[k - 1]
    x, y, w = 0.0 + x0, 0.0 + y0, 0.0 + w0
    z = s
    for m in range(k - 2, -1, -1):  # the powers s, s**2, ... and their coefficients
        cx, cy, cw = c[m]
        x, y, w = x + cx * z, y + cy * z, w + cw * z
        if m:
            z = z * s
    return x, y, w


class Reference:
    """A cubic-spline reference through timed waypoints.

    Parameters
    ----------
    waypoints
        (M, 3) poses x [m], y [m], theta [rad] (theta unwrapped).
    times_s
        (M,) strictly increasing times [s], starting at 0.
    step_end_times_s
        Times at which each step ends (on a beat) [s].
    beat_period_s
        Period of one beat [s].
    """

    def __init__(
        self,
        waypoints: np.ndarray,
        times_s: np.ndarray,
        step_end_times_s: np.ndarray,
        beat_period_s: float,
    ) -> None:
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.waypoint_times_s = np.asarray(times_s, dtype=float)
        self.step_end_times_s = np.asarray(step_end_times_s, dtype=float)
        self.beat_period_s = float(beat_period_s)
        self._spline = clamped_cubic_spline(self.waypoint_times_s, self.waypoints)
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)
        self.duration_s = float(self.waypoint_times_s[-1])
        # The scalar fast path (one tick's pose and velocity): the same arithmetic as the array
        # evaluation, on Python floats, without its per-call array handling (~25 us -> ~4 us).
        self._breaks = [float(b) for b in self._spline.x]
        # The MPC's horizon (window): pose and velocity in one evaluation, as (intervals, 6)
        # coefficients by ascending power; the velocity's cubic coefficient is zero, and adding
        # its zero term changes no value (a sum that starts at 0.0 + c is never -0.0).
        zero = np.zeros_like(self._spline._ascending[0])
        self._window_powers = [
            np.ascontiguousarray(np.hstack((pose, self._d1._ascending[m] if m < 3 else zero)))
            for m, pose in enumerate(self._spline._ascending)
        ]

    @property
    def start_pose(self) -> np.ndarray:
        """Pose at t = 0."""
        return self.waypoints[0].copy()

    @property
    def end_pose(self) -> np.ndarray:
        """Pose at the end of the routine."""
        return self.waypoints[-1].copy()

    def _clip(self, t_s: float | np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)

    def _inside(self, t_s: float | np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return (t >= 0.0) & (t <= self.duration_s)

    def _scalar(self, pp: _PiecewiseCubic, t: float) -> np.ndarray:
        """``pp(t)`` for one finite time already clipped to the routine, bit for bit.

        The array evaluation (scipy's ``PPoly``) sums ``c[k-1-m, i] * s**m`` (powers by repeated
        multiplication, not Horner) on the interval ``i`` with ``x[i] <= t < x[i+1]`` (the last
        interval for ``t = x[-1]``); this does the same sums in the same order.
        """
        i, start = self._interval(t)
        return np.array(_sums(pp.table[i], t - start))

    def _interval(self, t: float) -> tuple[int, float]:
        """The interval of a finite clipped time (``_PiecewiseCubic``'s) and its start [s]."""
        breaks = self._breaks
        i = min(max(bisect.bisect_right(breaks, t) - 1, 0), len(breaks) - 2)
        return i, breaks[i]

    def pose_velocity(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(pose(t_s), velocity(t_s))`` of one time [s], bit for bit (one interval search)."""
        if not (isinstance(t_s, (float, int)) and math.isfinite(t_s)):
            return self.pose(t_s), self.velocity(t_s)
        t = float(t_s)
        tc = min(max(t, 0.0), self.duration_s)
        i, start = self._interval(tc)
        s = tc - start
        pose = np.array(_sums(self._spline.table[i], s))
        vel = np.array(_sums(self._d1.table[i], s))
        return pose, (vel if 0.0 <= t <= self.duration_s else vel * False)

    def pose(self, t_s: float | np.ndarray) -> np.ndarray:
        """Desired pose at time(s) t [s]: (3,) or (N, 3); held at the ends outside the routine."""
        if isinstance(t_s, (float, int)) and math.isfinite(t_s):
            return self._scalar(self._spline, min(max(float(t_s), 0.0), self.duration_s))
        return np.asarray(self._spline(self._clip(t_s)))

    def velocity(self, t_s: float | np.ndarray) -> np.ndarray:
        """Desired world-frame velocity (vx, vy, omega); zero outside the routine."""
        if isinstance(t_s, (float, int)) and math.isfinite(t_s):
            t = float(t_s)
            v1 = self._scalar(self._d1, min(max(t, 0.0), self.duration_s))
            # inside, the mask's product (times 1.0) changes no value: skipped
            return v1 if 0.0 <= t <= self.duration_s else v1 * False
        v = np.asarray(self._d1(self._clip(t_s)))
        inside = self._inside(t_s)
        return v * (inside[..., None] if v.ndim > 1 else inside)

    def window(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(pose(times_s), velocity(times_s))`` of a 1-D array of times, bit for bit.

        The MPC's horizon every tick: both evaluated at once (one interval search, one set of
        powers) into two contiguous (n, 3) arrays, and without the clip and the inside mask when
        every time is inside the routine (they change nothing there). About 1.5x the time of
        scipy's compiled ``PPoly`` evaluation (NumPy calls on (n, 6) arrays); the price of not
        importing ``scipy.interpolate``.
        """
        t = np.asarray(times_s, dtype=float)
        if t.ndim != 1:
            return self.pose(t), self.velocity(t)
        n = t.shape[0]
        inside = n > 0 and float(t.min()) >= 0.0 and float(t.max()) <= self.duration_s
        tc = np.ascontiguousarray(t if inside else self._clip(t))
        both = _evaluate(self._window_powers, self._spline, tc)
        pose, vel = both[:, :3].copy(), both[:, 3:].copy()
        if not inside:
            vel = vel * self._inside(t)[:, None]
        return pose, vel

    def acceleration(self, t_s: float | np.ndarray) -> np.ndarray:
        """Desired world-frame acceleration; zero outside the routine."""
        a = np.asarray(self._d2(self._clip(t_s)))
        inside = self._inside(t_s)
        return a * (inside[..., None] if a.ndim > 1 else inside)

    def mean_velocity(self, t0_s: float, t1_s: float) -> np.ndarray:
        """Exact mean velocity over [t0, t1]: (pose(t1) - pose(t0)) / (t1 - t0)."""
        return (self.pose(t1_s) - self.pose(t0_s)) / (t1_s - t0_s)

    def waypoint_index(self, t_s: float) -> int:
        """Index of the last waypoint reached at time t."""
        return int(np.searchsorted(self.waypoint_times_s, t_s, side="right") - 1)


def build_reference(config: ReferenceConfig) -> Reference:
    """Build the routine's reference from the step library and the tempo.

    Raises
    ------
    ConfigError
        If a step is not in :data:`STEP_LIBRARY`.
    """
    beat_s = 60.0 / config.tempo_bpm
    pose = np.array(config.start_pose, dtype=float)
    points = [pose[None, :]]
    times = [np.zeros(1)]
    ends = []
    t0 = 0.0
    for i, spec in enumerate(config.routine):
        name = spec.step.upper()
        if name not in STEP_LIBRARY:
            raise ConfigError(
                [(f"reference.routine.{i}.step", spec.step, f"one of {sorted(STEP_LIBRARY)}")]
            )
        local = STEP_LIBRARY[name] * np.array([spec.scale, spec.scale, 1.0])
        duration = (
            spec.duration_s
            if spec.duration_s is not None
            else (spec.beats or config.beats_per_step) * beat_s
        )
        world = _compose(pose, local)
        n = len(local) - 1
        points.append(world[1:])
        times.append(t0 + duration * np.arange(1, n + 1) / n)
        t0 += duration
        ends.append(t0)
        pose = world[-1].copy()
    reference = Reference(np.vstack(points), np.concatenate(times), np.array(ends), beat_s)
    log.debug("reference: %d waypoints over %.2f s", len(reference.waypoints), t0)
    return reference
