"""Sanity detectors beside the safety supervisor (issue 15): a frozen IMU and a diverging plant.

:class:`StuckImuDetector`
    An IMU that repeats one reading (a frozen driver, a stuck bus, a sensor in a latched fault)
    looks plausible to every other check: finite, unsaturated, upright. It is recognised from
    the robot's own motion: while the base's measured or commanded velocity changes, a working
    accelerometer and gyro cannot read the same values sample after sample. When either sensor's
    three axes stay within ``stuck_*_span`` (0: exact repeats) for ``stuck_window_s`` while the
    base velocity changes by more than ``stuck_excitation_mps`` (or the yaw rate by more than
    ``stuck_excitation_radps``), the detector reports a fault sign. The supervisor treats it as
    an estimator fault: reduced speed at once, and a latched stop (``estimator_stop``) if it
    lasts ``safety.fault_stop_s``, because the person's force cannot be observed through a frozen
    sensor. A frozen reading while the base stands still is not distinguishable from a still
    robot and is not reported.

:class:`DivergenceDetector`
    A plant (in simulation) or an odometry stream (on a robot) whose state is non-finite or
    beyond any physical value (speed above ``divergence_max_speed_mps``, a torso angle beyond
    ``divergence_max_tilt_rad``) has diverged; nothing computed from it can be trusted. The
    simulation stops and raises :class:`~dancempc.errors.DivergenceError`, naming the time and
    the value (the command line exits 2 with that message).

Both only read what they are given, never the clock, so they are deterministic.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from dancempc.config import DetectorsConfig
from dancempc.floats import FLOAT64
from dancempc.types import ImuSample

__all__ = ["DivergenceDetector", "StuckImuDetector"]

log = logging.getLogger(__name__)


def _floats(values: Any) -> list[float]:
    """The entries of a vector as Python floats (an array's ``tolist`` when it is float64)."""
    if type(values) is np.ndarray and values.dtype is FLOAT64 and values.ndim == 1:
        out: list[float] = values.tolist()
        return out
    return [float(v) for v in values]


class _FrozenRun:
    """Consecutive samples of one sensor (3 axes) that stay within ``span`` of the first.

    Python floats, not numpy: it runs for every IMU sample, and three-element numpy arithmetic
    costs more in call overhead than the comparison itself.
    """

    def __init__(self, span: float) -> None:
        self.span = float(span)
        self.ref: tuple[float, float, float] | None = None
        self.count = 0

    def add(self, values: tuple[float, float, float]) -> bool:
        """Add a finite sample; True if it started a new run (the reading changed)."""
        ref = self.ref
        if ref is not None and (
            max(abs(values[0] - ref[0]), abs(values[1] - ref[1]), abs(values[2] - ref[2]))
            <= self.span
        ):
            self.count += 1
            return False
        self.ref = values
        self.count = 1
        return True


class _Range:
    """Running min and max of a vector since the last reset (Python floats)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._empty_lo = (math.inf,) * n
        self._empty_hi = (-math.inf,) * n
        self.reset()

    def reset(self) -> None:
        # shared tuples, never changed: add() makes new ones (reset runs for most IMU samples)
        self.lo: tuple[float, ...] = self._empty_lo
        self.hi: tuple[float, ...] = self._empty_hi

    def add(self, values: list[float]) -> None:
        if all(map(math.isfinite, values)):
            self.add_finite(values)

    def add_finite(self, values: list[float]) -> None:
        """:meth:`add` of values known to be finite."""
        if self.lo is self._empty_lo:
            # the first values since the reset are both bounds (min(inf, v) and max(-inf, v)
            # are v): a working IMU's reading changes every sample, so this is the usual case
            self.lo = self.hi = tuple(values)
            return
        # min(lo, v) is ``v if v < lo else lo`` (the bound kept on ties), max(hi, v) alike
        self.lo = tuple(map(min, self.lo, values))
        self.hi = tuple(map(max, self.hi, values))

    def span(self) -> list[float]:
        if self.lo is self.hi:  # one set of finite values: hi - lo is 0.0 for each
            return [0.0] * self.n
        return [hi - lo if hi >= lo else 0.0 for lo, hi in zip(self.lo, self.hi, strict=True)]


class StuckImuDetector:
    """Reports a frozen accelerometer or gyro while the base moves (see the module docstring).

    Parameters
    ----------
    config
        ``safety.detectors``.
    imu_rate_hz
        The IMU's sample rate [Hz] (samples are counted, not timed).
    """

    SENSORS = ("accelerometer", "gyro")

    def __init__(self, config: DetectorsConfig, imu_rate_hz: float) -> None:
        self.config = config
        self._window = max(2, int(math.ceil(config.stuck_window_s * imu_rate_hz - 1e-9)))
        self._rate = float(imu_rate_hz)
        self._runs = {
            "accelerometer": _FrozenRun(config.stuck_acc_span_mps2),
            "gyro": _FrozenRun(config.stuck_gyro_span_radps),
        }
        # Excitation (velocity and command ranges) since each sensor's run began.
        self._motion = {name: _Range(6) for name in self.SENSORS}
        # the same objects by attribute: observe() runs for every IMU sample
        self._enabled = bool(config.enabled)
        self._acc_run, self._gyro_run = self._runs["accelerometer"], self._runs["gyro"]
        self._acc_motion = self._motion["accelerometer"]
        self._gyro_motion = self._motion["gyro"]
        self._sensors = tuple((name, self._runs[name], self._motion[name]) for name in self.SENSORS)
        self.stuck: dict[str, bool] = dict.fromkeys(self.SENSORS, False)
        """Whether each sensor is judged frozen now."""

    def observe(self, sample: ImuSample) -> None:
        """One IMU sample (before or after the gyro offset: only changes matter)."""
        if not self._enabled:
            return
        for run, motion, raw in (
            (self._acc_run, self._acc_motion, sample.acc_mps2),
            (self._gyro_run, self._gyro_motion, sample.gyro_radps),
        ):
            x, y, z = raw.tolist() if isinstance(raw, np.ndarray) else (float(v) for v in raw)
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                continue  # non-finite samples are the estimator-health rule's business
            if run.add((x, y, z)):
                motion.reset()

    def observe_values(
        self, ax: float, ay: float, az: float, gx: float, gy: float, gz: float
    ) -> None:
        """:meth:`observe` of a sample given as its floats (the controller's per-sample path).

        Specific force ``ax, ay, az`` [m/s^2] and gyro ``gx, gy, gz`` [rad/s], as read.
        """
        if not self._enabled:
            return
        isfinite = math.isfinite
        if isfinite(ax) and isfinite(ay) and isfinite(az) and self._acc_run.add((ax, ay, az)):
            self._acc_motion.reset()
        if isfinite(gx) and isfinite(gy) and isfinite(gz) and self._gyro_run.add((gx, gy, gz)):
            self._gyro_motion.reset()

    def tick(self, velocity_world: Any, cmd_world: Any) -> list[str]:
        """Update with this tick's measured and commanded velocity; return the fault signs.

        Parameters
        ----------
        velocity_world
            Measured base velocity (vx [m/s], vy [m/s], omega [rad/s]).
        cmd_world
            The command sent this tick (same units).
        """
        if not self.config.enabled:
            return []
        cfg = self.config
        motion = _floats(velocity_world) + _floats(cmd_world)
        finite = all(map(math.isfinite, motion))
        hypot = math.hypot
        signs = []
        window = self._window
        for name, run, motion_range in self._sensors:
            if finite:
                motion_range.add_finite(motion)
            if run.count < window:  # not frozen whatever the motion (a working IMU's case)
                self.stuck[name] = False
                continue
            span = motion_range.span()
            dv = max(hypot(span[0], span[1]), hypot(span[3], span[4]))
            dw = max(span[2], span[5])
            excited = dv > cfg.stuck_excitation_mps or dw > cfg.stuck_excitation_radps
            frozen = excited  # (run.count >= window)
            if frozen and not self.stuck[name]:
                log.warning(
                    "IMU %s frozen at %s for %d samples while the base velocity changed by "
                    "%.3g m/s, the yaw rate by %.3g rad/s",
                    name,
                    np.array2string(
                        np.array(run.ref if run.ref is not None else (0.0, 0.0, 0.0)), precision=4
                    ),
                    run.count,
                    dv,
                    dw,
                )
            self.stuck[name] = frozen
            if frozen:
                signs.append(
                    f"IMU {name} frozen for {run.count / self._rate:.2f} s while the base moved "
                    f"(velocity change {dv:.3g} m/s, yaw rate change {dw:.3g} rad/s)"
                )
        return signs


class DivergenceDetector:
    """Checks a plant or odometry state for non-finite or physically impossible values.

    Parameters
    ----------
    config
        ``safety.detectors``.
    """

    def __init__(self, config: DetectorsConfig) -> None:
        self.config = config

    def check(self, pose: Any, velocity: Any, torso_rad: Any = None) -> str | None:
        """A sentence naming what diverged, or None if the state is plausible.

        Parameters
        ----------
        pose
            (x [m], y [m], theta [rad]).
        velocity
            (vx [m/s], vy [m/s], omega [rad/s]).
        torso_rad
            The torso's angles (roll, pitch, twist) [rad] if known (simulation), else None.
        """
        cfg = self.config
        pose = np.asarray(pose, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        if not (np.isfinite(pose).all() and np.isfinite(velocity).all()):
            return f"non-finite base state (pose {pose.tolist()}, velocity {velocity.tolist()})"
        speed = math.hypot(velocity[0], velocity[1])
        if speed > cfg.divergence_max_speed_mps:
            return f"base speed {speed:.4g} m/s > {cfg.divergence_max_speed_mps:g} m/s"
        if torso_rad is not None:
            torso = np.asarray(torso_rad, dtype=float)
            if not np.isfinite(torso).all():
                return f"non-finite torso angles {torso.tolist()}"
            tilt = float(abs(torso[:2]).max())
            if tilt > cfg.divergence_max_tilt_rad:
                return (
                    f"torso tilt {tilt:.4g} rad > {cfg.divergence_max_tilt_rad:g} rad "
                    "(far beyond the springs' travel)"
                )
        return None
