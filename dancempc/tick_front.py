"""A tick's torso angles to the human's velocity in one C call (issue 13).

``Controller.tick`` turns the estimated angles into the velocity the human asks for: relative
angles (eq. 10) less the self-motion tilt, the dead-band (11), the force map (12), the
spring-law force, the state judgement (:class:`~dancempc.intent.IntentGate`), the admittance
(13, :class:`~dancempc.intent.Admittance`) and the world frame: ~25 small NumPy and Python
steps. :class:`TickFront` does the same operations in ``tick_front.c``, on the gate's and the
admittance's state (copied in and out each tick, so the Python objects stay the state). Given
the controller's self-motion model (``motion``) it also advances that model by the base's
acceleration first (``SelfMotionModel.step``): the model's state is then a view of the front's.

The Python code is the reference and runs whenever this does not apply: with partner following
(``intent.following.enabled``: its forces, phase and variable damping), without a compiler
(``control.compiled: auto``) or with ``control.compiled: python``. The 3x3 products are the
sums of their rows in order; NumPy's may differ in the last bit (tests/test_tick_front.py pins
the two at 1e-12, every gate branch, NaN and infinite angles).
"""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

import numpy as np

from dancempc.intent import Admittance, ForceMap, IntentGate
from dancempc.jit import load_checked
from dancempc.selfmotion import SelfMotionModel

__all__ = ["TickFront"]

_SOURCE = Path(__file__).with_name("tick_front.c")
_FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math")
_N_IO, _N_CONST = 50, 102
_OUT = slice(18, 40)
_ACCEL, _ADVANCE, _X = slice(40, 43), 43, slice(44, 50)


def _library() -> Any:
    dll = load_checked(
        "dancempc_tick_front", _SOURCE, _FLAGS, "dmpc_front_layout", (_N_IO, _N_CONST)
    )
    dll.dmpc_front_run.restype = None
    dll.dmpc_front_run.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    return dll


class TickFront:
    """The controller's angles -> human velocity, one C call a tick.

    Parameters
    ----------
    thresholds, mode
        The dead-band's thresholds (3) [rad] and mode (``zero`` or ``shrink``).
    force_map, spring_gain
        Eq. (12)'s map and the 3x3 spring law (relative angles -> handle force).
    gate, admittance
        The state judgement and the admittance whose state this advances.
    self_motion
        The self-motion tilt is subtracted (the caller passes it each tick).
    dt_s
        Control period [s].
    motion
        The self-motion model whose state this front keeps and advances (:meth:`step_motion`):
        its ``_x`` becomes a view of the front's state vector (``self_motion`` must be True).

    Raises RuntimeError if the C code cannot be built (no compiler).
    """

    def __init__(
        self,
        thresholds: list[float],
        mode: str,
        force_map: ForceMap,
        spring_gain: np.ndarray,
        gate: IntentGate,
        admittance: Admittance,
        self_motion: bool,
        dt_s: float,
        motion: SelfMotionModel | None = None,
    ) -> None:
        self._run = _library().dmpc_front_run
        self._gate, self._admittance = gate, admittance
        self.io = np.zeros(_N_IO)
        gcfg = gate.config
        self._consts = np.array(
            [
                0.0, 0.0, 0.0, float(self_motion), *thresholds, float(mode == "zero"),
                force_map._theta_max, *force_map._f_max.tolist(), *force_map._theta_c.tolist(),
                *np.asarray(spring_gain, dtype=float).ravel().tolist(),
                *gate._on, *gate._off, *gate._dwell_static, *gate._dwell_moving,
                float(gcfg.static_speed_mps), float(dt_s),
                *([0.0] * 9),
                float(motion is not None),
                *(motion._ad.ravel().tolist() if motion is not None else [0.0] * 36),
                *(motion._bd.ravel().tolist() if motion is not None else [0.0] * 18),
            ],
            dtype=float,
        )  # fmt: skip
        assert self._consts.size == _N_CONST
        if motion is not None:
            if not self_motion or motion._ad.shape != (6, 6) or motion._bd.shape != (6, 3):
                raise ValueError("the front keeps a (6, 6), (6, 3) self-motion model's state")
            self.io[_X] = motion._x
            motion._x = self.io[_X]  # (its reset() and tilt_rad read and write it in place)
        self._motion = motion
        self._axes: Any = None
        self._baseline: np.ndarray | None = None
        self._addresses = (self.io.ctypes.data, self._consts.ctypes.data)

    def use_baseline(self, baseline: np.ndarray | None) -> None:
        """The calibration's baseline angles (3) [rad] (copied when it is a new array)."""
        if baseline is not self._baseline:
            if baseline is None:
                raise ValueError("the tick front needs the calibration's baseline")
            self._consts[0:3] = baseline
            self._baseline = baseline

    def _load(self, angles: np.ndarray) -> None:
        """The admittance's axis constants (when they changed) and this tick's angles."""
        axes = self._admittance._axes
        if axes is not self._axes:  # (the damping changed, or the first tick)
            a, one_minus_a, d = zip(*axes, strict=True)
            self._consts[38:47] = (*a, *one_minus_a, *d)
            self._axes = axes
        self.io[0:3] = angles

    def _run_tick(self, vx_ref: float, vy_ref: float, theta: float) -> np.ndarray:
        """The C call on the loaded inputs; a fresh copy of its outputs.

        The gate's and the admittance's state go in before the call and are written back after.
        """
        io, gate, adm = self.io, self._gate, self._admittance
        io[6:18] = (vx_ref, vy_ref, theta, *gate._state, *gate._dwell_s, *adm._velocity)
        self._run(*self._addresses)
        s0, s1, s2, d0, d1, d2, v0, v1, v2 = io[9:18].tolist()
        gate._state = [int(s0), int(s1), int(s2)]
        gate._dwell_s = [d0, d1, d2]
        adm._velocity = [v0, v1, v2]
        return io[_OUT].copy()

    def step(
        self,
        angles: np.ndarray,
        tilt: np.ndarray | None,
        vx_ref: float,
        vy_ref: float,
        theta: float,
    ) -> tuple[Any, ...]:
        """One tick; the gate and the admittance advanced.

        Returns ``(relative, force_est, force_spring, accepted, active, qh_body, qh_world,
        desired_speed)`` as ``Controller.tick``'s Python code makes them: fresh (3,) arrays,
        ``active`` of bools, the speed a float.
        """
        io = self.io
        self._load(angles)
        if tilt is not None:
            io[3:6] = tilt
        out = self._run_tick(vx_ref, vy_ref, theta)
        return (
            out[0:3], out[3:6], out[6:9], out[9:12], out[12:15] > 0.0, out[15:18],
            out[18:21], float(out[21]),
        )  # fmt: skip

    def step_views(
        self,
        angles: np.ndarray,
        tilt: np.ndarray | None,
        vx_ref: float,
        vy_ref: float,
        theta: float,
        accel: tuple[float, float, float] | None = None,
    ) -> tuple[Any, ...]:
        """:meth:`step` as views of one fresh copy of its outputs.

        ``(relative, force_est, force_spring, accepted, active, active as floats (1, 0),
        qh_body, qh_world)``. With the front's own self-motion model (``motion``) ``tilt`` is
        not read: the model is advanced first by the base's world-frame acceleration ``accel``
        (``SelfMotionModel.step(rotation_world_to_body(theta) @ accel)``; None: not advanced)
        and its tilt subtracted.
        """
        io = self.io
        self._load(angles)
        if self._motion is not None:
            if accel is None:
                io[_ADVANCE] = 0.0
            else:
                io[_ADVANCE] = 1.0
                io[_ACCEL] = accel
        elif tilt is not None:
            io[3:6] = tilt
        out = self._run_tick(vx_ref, vy_ref, theta)
        active_f = out[12:15]
        return (
            out[0:3], out[3:6], out[6:9], out[9:12], active_f > 0.0, active_f, out[15:18],
            out[18:21],
        )  # fmt: skip
