"""Sanity detectors beside the safety supervisor (issue 15): a frozen IMU and a diverging plant.

:class:`StuckImuDetector`
    An IMU that repeats one reading (a frozen driver, a stuck bus, a sensor in a latched fault)
    looks plausible to every other check: finite, unsaturated, upright. It is recognised from
    the robot's own motion: while the base's measured or commanded velocity changes, a working
    accelerometer and gyro cannot read the same values sample after sample. When either sensor's
    three axes stay within ``stuck_*_span`` (0: exact repeats) for ``stuck_window_s`` while the
    base velocity changes by more than ``stuck_excitation_mps`` (or the yaw rate by more than
    ``stuck_excitation_radps``), the detector reports a fault sign. The change is the largest
    distance of the measured or the commanded planar velocity from its value when the sensor's
    run began (and of the yaw rate): a turn of the world changes none of it. (The per-axis
    ranges used before were the diagonal of a world-aligned box: the same motion in a turned
    world was detected at another tick.) The supervisor treats it as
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


class _Excursion:
    """Largest change of a (vx, vy, omega, cmd vx, cmd vy, cmd omega) since the last reset.

    ``dv``: the planar distance of the measured or the commanded velocity from its first value
    after the reset [m/s]; ``dw``: the yaw rate's, measured or commanded [rad/s]. Distances,
    not per-axis ranges: invariant under a rotation of the world.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.first: list[float] | None = None
        self.dv = 0.0
        self.dw = 0.0

    def add_finite(self, v: list[float]) -> None:
        """One tick's finite values."""
        f = self.first
        if f is None:
            self.first = v
            return
        dv = max(math.hypot(v[0] - f[0], v[1] - f[1]), math.hypot(v[3] - f[3], v[4] - f[4]))
        dw = max(abs(v[2] - f[2]), abs(v[5] - f[5]))
        if dv > self.dv:
            self.dv = dv
        if dw > self.dw:
            self.dw = dw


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
        # Excitation (velocity and command changes) since each sensor's run began.
        self._motion = {name: _Excursion() for name in self.SENSORS}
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
        signs = []
        window = self._window
        for name, run, motion_range in self._sensors:
            if finite:
                motion_range.add_finite(motion)
            if run.count < window:  # not frozen whatever the motion (a working IMU's case)
                self.stuck[name] = False
                continue
            dv, dw = motion_range.dv, motion_range.dw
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
