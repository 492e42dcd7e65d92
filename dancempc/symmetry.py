"""Rigid motions and mirror images of an experiment, for invariance tests.

A dance does not care where on the floor it starts or which way the robot faces: moving the whole
world by a rigid motion (a translation and a turn about z) must leave every metric unchanged, and
the left-right mirror image of an experiment (Closed Change Left with a push from the left vs
Closed Change Right with a push from the right) must give the same metrics too.

Everything in an experiment is given in a body frame (force windows, IMU, estimator, drive)
except the routine's ``reference.start_pose``, the leading partner's ``offset_m`` and the MPC's
dance ``floor``, which are world frame; :func:`moved` transforms exactly those.

:func:`mirrored` reflects about the world x axis (y -> -y): the start pose, the routine (each step
by its mirror, :data:`MIRROR_STEPS`), the force windows (``fy`` and the torque change sign; a
distribution of a window's direction angle or torque is drawn with its sign flipped, so every
seed's person is mirrored too), the partner's offset, the floor, and the IMU biases (a
reflection flips the axial vector of the gyro: ``(wx, wy, wz) -> (-wx, wy, -wz)``; the
accelerometer ``(ax, ay, az) -> (ax, -ay, az)``). It cannot
mirror the IMU's *noise realisation* (each axis draws its own samples), so a mirror is exact only
with the noise off (:func:`noise_free`); and the ``omni3`` drive (wheels at 90, 210, 330 deg) is
not left-right symmetric (its mirror is the same drive turned by 180 deg), so wheel-space numbers
differ under a mirror unless the drive is ``mecanum4`` or ``differential``.
"""

from __future__ import annotations

import math
import re
from typing import Any

from dancempc.config import ExperimentConfig, load_dict

__all__ = [
    "MIRROR_STEPS",
    "MIRROR_SYMMETRIC_DRIVES",
    "SymmetryError",
    "mirror_defined",
    "mirrored",
    "moved",
    "noise_free",
]

MIRROR_STEPS: dict[str, str] = {"CCL": "CCR", "CCR": "CCL", "NT": "RT", "RT": "NT", "REST": "REST"}
"""Each step of the library whose mirror image is also in the library, and that mirror."""

MIRROR_SYMMETRIC_DRIVES: frozenset[str] = frozenset({"mecanum4", "differential"})
"""Drives whose wheel layout is its own left-right mirror image."""

_RIGHT_ANGLE_TOL = 1e-12

_MIRROR_SIGNED = re.compile(r"human\.windows\.\d+\.(direction|torque_nm)$")
"""Keys of ``variability`` whose draw changes sign in the mirror image (the direction's angle
from body +x, the torque about z)."""


class SymmetryError(ValueError):
    """The transformation is not defined for this experiment (says why)."""


def _rotate(x: float, y: float, angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * x - s * y, s * x + c * y


def _floor_moved(
    floor: tuple[float, float, float, float], dx: float, dy: float, dtheta: float
) -> list[float]:
    quarter = dtheta / (0.5 * math.pi)
    if abs(quarter - round(quarter)) > _RIGHT_ANGLE_TOL:
        raise SymmetryError(
            "corrector.mpc.floor is an axis-aligned rectangle: only a turn by a multiple of"
            f" 90 deg keeps it one (got {math.degrees(dtheta):.6g} deg)"
        )
    xs, ys = [], []
    for x in floor[:2]:
        for y in floor[2:]:
            u, v = _rotate(x, y, dtheta)
            xs.append(u + dx)
            ys.append(v + dy)
    return [min(xs), max(xs), min(ys), max(ys)]


def moved(
    config: ExperimentConfig, dx_m: float, dy_m: float, dtheta_rad: float
) -> ExperimentConfig:
    """``config`` with the world moved by a rigid motion.

    The world turns by ``dtheta_rad`` about the origin, then translates by ``(dx_m, dy_m)``.

    Raises :class:`SymmetryError` if the experiment has a ``floor`` and the turn is not a multiple
    of 90 deg.
    """
    data = config.model_dump(mode="python")
    x, y, theta = data["reference"]["start_pose"]
    u, v = _rotate(x, y, dtheta_rad)
    data["reference"]["start_pose"] = [u + dx_m, v + dy_m, theta + dtheta_rad]
    leading = data["human"].get("leading")
    if leading is not None:
        ox, oy = leading["offset_m"]
        leading["offset_m"] = list(_rotate(ox, oy, dtheta_rad))
    floor = data["corrector"]["mpc"].get("floor")
    if floor is not None:
        data["corrector"]["mpc"]["floor"] = _floor_moved(floor, dx_m, dy_m, dtheta_rad)
    return load_dict(data, source=f"{config.name} (moved)")


def mirror_defined(config: ExperimentConfig) -> str | None:
    """``None`` if :func:`mirrored` can mirror ``config``, else why not."""
    missing = sorted({s.step.upper() for s in config.reference.routine} - set(MIRROR_STEPS))
    if missing:
        return (
            f"no mirror image in the step library for {missing} (mirrored: {sorted(MIRROR_STEPS)})"
        )
    if config.imu.fault_saturation_start_s is not None:
        # its full-scale readings take one drawn sign per axis: the mirror's would flip gyro x,
        # gyro z and acc y, which no configuration says
        return "imu.fault_saturation_start_s: the saturation's signs are drawn, not mirrored"
    return None


def mirrored(config: ExperimentConfig) -> ExperimentConfig:
    """The left-right mirror image of ``config`` (reflection y -> -y of the world).

    Raises :class:`SymmetryError` if a step of the routine has no mirror in the library.
    """
    why = mirror_defined(config)
    if why is not None:
        raise SymmetryError(why)
    data = config.model_dump(mode="python")
    ref = data["reference"]
    x, y, theta = ref["start_pose"]
    ref["start_pose"] = [x, -y, -theta]
    for step in ref["routine"]:
        step["step"] = MIRROR_STEPS[step["step"].upper()]
    human = data["human"]
    for window in human["windows"]:
        window["direction"] = [window["direction"][0], -window["direction"][1]]
        window["torque_nm"] = -window["torque_nm"]
    if human.get("leading") is not None:
        ox, oy = human["leading"]["offset_m"]
        human["leading"]["offset_m"] = [ox, -oy]
    floor = data["corrector"]["mpc"].get("floor")
    if floor is not None:
        data["corrector"]["mpc"]["floor"] = [floor[0], floor[1], -floor[3], -floor[2]]
    for key, dist in data["variability"].items():
        if _MIRROR_SIGNED.match(key):  # a drawn angle or torque: the same draw, sign flipped
            dist["negated"] = not dist.get("negated", False)
    imu = data["imu"]
    for key in ("gyro_bias_radps", "fault_bias_step_radps"):
        bx, by, bz = imu[key]
        imu[key] = [-bx, by, -bz]
    ax, ay, az = imu["acc_bias_mps2"]
    imu["acc_bias_mps2"] = [ax, -ay, az]
    return load_dict(data, source=f"{config.name} (mirrored)")


def noise_free(config: ExperimentConfig, **updates: Any) -> ExperimentConfig:
    """``config`` with the IMU's random noise off (biases kept), plus dotted-key ``updates``."""
    return config.with_updates({"imu.gyro_noise_radps": 0.0, "imu.acc_noise_mps2": 0.0, **updates})
