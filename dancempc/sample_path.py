"""A control tick's IMU samples in one C call (issue 13).

The paper estimator, its rest detector and twist channel, and the stuck-IMU detector.

:meth:`Controller.observe <dancempc.controller.Controller.observe>` runs, per IMU sample,
:meth:`AttitudeEstimator.update_values <dancempc.estimation.AttitudeEstimator.update_values>`,
the supervisor's sample count and
:meth:`StuckImuDetector.observe_values <dancempc.detectors.StuckImuDetector.observe_values>`:
~12 us of Python per sample, four samples a tick at 200 Hz / 50 Hz. With
``estimator.sample_path: compiled`` (or ``auto`` where a C compiler is found) the controller
keeps each sample's numbers in a buffer (:meth:`SamplePath.add`) and :meth:`SamplePath.flush`
runs them before anything reads the estimate (the tick, or a read of ``Controller.estimator``
or ``Controller.supervisor``): the Python objects' state is copied into one float vector,
``sample_path.c`` advances it over the usual samples, and it is copied back once.

The Python code stays the reference and the only implementation of everything unusual: the C
code handles a sample only when it needs no flag (finite timestamp ``0 < dt <= 1.5 dt_s`` and
``<= max_dt``, every value finite and in range, the covariance positive definite after the
update, both axes' covariances equal -- always so with the paper's configuration); before the
first sample that does not, it stops, and that sample runs through the Python code (with its
flags, logging and resets), then the C code continues. The first samples (before the
estimator and the rest detector are initialised) are Python's too. The operations are those of
the Python code, in the same order, compiled without fused multiply-adds; only ``hypot`` is the
C library's rather than CPython's (they differ in the last bit for ~0.6 % of arguments).
tests/test_sample_path.py pins the two paths against each other on random sequences (NaN,
infinities, saturation, timestamp faults, rest, a frozen IMU).
"""

from __future__ import annotations

import ctypes
import logging
from pathlib import Path
from typing import Any, get_args

import numpy as np

from dancempc.config import SamplePathMode
from dancempc.detectors import StuckImuDetector
from dancempc.estimation import BASE_STILL_EPS, AttitudeEstimator, EstimateFlag
from dancempc.jit import compile_source
from dancempc.safety import SafetySupervisor

__all__ = ["SAMPLE_PATH_MODES", "SamplePath", "make_sample_path"]

logger = logging.getLogger(__name__)

SAMPLE_PATH_MODES: tuple[str, ...] = get_args(SamplePathMode)
"""``estimator.sample_path``: how the controller runs its IMU samples."""

_SOURCE = Path(__file__).with_name("sample_path.c")
_FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math")
"""No fused multiply-adds, no reassociation: the Python code's roundings."""

# the state vector's layout (sample_path.c's S_* enum, in order)
_S_NAMES = (
    "ra rb pa pb p00 p01 p11 k0 k1 t_last twist rate0 rate1 rate2 base_still "
    "glp0 glp1 glp2 alp0 alp1 alp2 rest_t rest bias0 bias1 bias2 ch_twist prev_rest zeroing "
    "acc_ref0 acc_ref1 acc_ref2 acc_count acc_has_ref gyr_ref0 gyr_ref1 gyr_ref2 gyr_count "
    "gyr_has_ref acc_reset gyr_reset"
).split()
_N_STATE, _N_CONST, _N_ROW = len(_S_NAMES), 24, 14
_ACC_RESET, _GYR_RESET = _S_NAMES.index("acc_reset"), _S_NAMES.index("gyr_reset")

_LOADED: dict[Path, Any] = {}


def _library() -> Any:
    """The compiled sample path (built once, cached like the tick map); RuntimeError if not."""
    lib = compile_source("dancempc_sample_path", _SOURCE.read_text(), _FLAGS)
    if lib not in _LOADED:
        dll = ctypes.CDLL(str(lib))
        dll.dmpc_samples_layout.restype = ctypes.c_int
        dll.dmpc_samples_layout.argtypes = [ctypes.c_int]
        sizes = tuple(dll.dmpc_samples_layout(i) for i in range(3))
        if sizes != (_N_STATE, _N_CONST, _N_ROW):  # (cannot happen: the two files together)
            raise RuntimeError(f"sample_path.c's layout {sizes} is not sample_path.py's")
        run = dll.dmpc_samples_run
        run.restype = ctypes.c_int
        run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        _LOADED[lib] = dll
    return _LOADED[lib]


class SamplePath:
    """One controller's IMU samples, buffered and run in C before the estimate is read.

    Parameters
    ----------
    estimator, supervisor, stuck
        The controller's paper estimator, safety supervisor and stuck-IMU detector: their state
        is what the C code advances (copied in and out at each :meth:`flush`).
    capacity
        Samples buffered before a :meth:`flush` is forced.

    Raises RuntimeError if the C code cannot be built (no compiler).
    """

    def __init__(
        self,
        estimator: AttitudeEstimator,
        supervisor: SafetySupervisor,
        stuck: StuckImuDetector,
        capacity: int = 64,
    ) -> None:
        dll = _library()
        self._estimator, self._supervisor, self._stuck = estimator, supervisor, stuck
        self._capacity = max(int(capacity), 1)
        self._rows = np.zeros((self._capacity, _N_ROW))
        self._state = np.zeros(_N_STATE)
        self._consts = self._constants()
        self._n = 0
        self._objects: list[tuple[float, Any, Any, Any, Any]] = []
        """Per buffered sample, what the Python path needs of it: the timestamp, the gyro with
        the offset removed, the specific force and the base's yaw rate and acceleration."""
        self._run = dll.dmpc_samples_run
        self._addresses = (self._state.ctypes.data, self._consts.ctypes.data)
        self._row_address = self._rows.ctypes.data
        self.n_compiled = 0
        """Samples the C code ran so far (the others ran through the Python code)."""

    def _constants(self) -> np.ndarray:
        est, stuck = self._estimator, self._stuck
        cfg, roll, rest, channel = est.config, est._roll, est._rest, est._twist_channel
        tau, rezero = channel.leak_time_constant_s, channel.rezero_threshold_rad
        det = stuck.config
        values = [
            est.dt_s, est._max_dt_s, est._gyro_limit, est._acc_limit, est._gyro_reject,
            roll.q_angle, roll.q_bias, roll.r_angle, float(est._euler_rates),
            float(cfg.self_motion_compensation), float(cfg.robot_aware_rest),
            rest._alpha, rest._th_g2, rest._th_a2, rest._clip, rest._min_t,
            1.0 if tau is None else tau, float(tau is not None),
            0.0 if rezero is None else rezero, float(rezero is not None),
            float(stuck._enabled), det.stuck_acc_span_mps2, det.stuck_gyro_span_radps,
            BASE_STILL_EPS,
        ]  # fmt: skip
        assert len(values) == _N_CONST
        return np.array(values, dtype=float)

    @property
    def pending(self) -> int:
        """Samples buffered, not yet run."""
        return self._n

    def add(
        self,
        t_s: float,
        g: tuple[float, float, float],
        a: tuple[float, float, float],
        yaw_rate: float,
        base_accel: tuple[float, float, float],
        raw_gyro: tuple[float, float, float],
    ) -> None:
        """Buffer one sample.

        Its timestamp [s], gyro without its offset [rad/s], specific force [m/s^2], the base's
        yaw rate [rad/s] and body acceleration, and the gyro as read.
        """
        if self._n == self._capacity:
            self.flush()
        i = self._n
        self._rows[i] = (t_s, *g, *a, yaw_rate, *base_accel, *raw_gyro)
        self._objects.append((t_s, g, a, yaw_rate, base_accel))
        self._n = i + 1

    def flush(self) -> None:
        """Run the buffered samples (C for the usual ones, Python for the others), in order."""
        n = self._n
        if not n:
            return
        i = 0
        try:
            while i < n:
                if self._ready():
                    self._pack()
                    row = self._row_address + i * 8 * _N_ROW
                    done = int(self._run(*self._addresses, row, n - i))
                    if done:
                        self._unpack(done)
                        i += done
                    if i >= n:
                        break
                self._python(i)
                i += 1
        finally:
            self._n = 0
            self._objects.clear()

    # -------------------------------------------------------------------------- pieces
    def _ready(self) -> bool:
        """The Python objects are in a state the C code continues (initialised, shared P)."""
        est = self._estimator
        roll, pitch = est._roll, est._pitch
        return (
            est._t_last is not None
            and est._initialised
            and est._rest._gyr_lp is not None
            and roll._p00 == pitch._p00
            and roll._p01 == pitch._p01
            and roll._p11 == pitch._p11
        )

    def _python(self, i: int) -> None:
        """Sample ``i`` through the Python code (``Controller.observe``'s calls)."""
        t_s, (gx, gy, gz), (ax, ay, az), yaw, base_accel = self._objects[i]
        flags = self._estimator.update_values(t_s, gx, gy, gz, ax, ay, az, yaw, base_accel)
        self._supervisor.observe_sample(flags)
        rx, ry, rz = self._rows[i, 11:14].tolist()
        self._stuck.observe_values(ax, ay, az, rx, ry, rz)

    def _pack(self) -> None:
        est, stuck = self._estimator, self._stuck
        roll, pitch, rest, channel = est._roll, est._pitch, est._rest, est._twist_channel
        acc, gyr = stuck._acc_run, stuck._gyro_run
        acc_ref = acc.ref if acc.ref is not None else (0.0, 0.0, 0.0)
        gyr_ref = gyr.ref if gyr.ref is not None else (0.0, 0.0, 0.0)
        glp = rest._gyr_lp
        assert glp is not None and est._t_last is not None
        self._state[:] = (
            roll._angle, roll._bias, pitch._angle, pitch._bias,
            roll._p00, roll._p01, roll._p11, roll._k0, roll._k1, est._t_last, est._twist,
            *est._last_rate, float(est._base_still),
            *glp, *rest._acc_lp, rest._rest_t, float(rest.rest), *rest.bias_radps,
            channel.twist_rad, float(channel._prev_rest), float(channel._zeroing),
            *acc_ref, acc.count, float(acc.ref is not None),
            *gyr_ref, gyr.count, float(gyr.ref is not None),
            0.0, 0.0,
        )  # fmt: skip

    def _unpack(self, done: int) -> None:
        est, stuck = self._estimator, self._stuck
        roll, pitch, rest, channel = est._roll, est._pitch, est._rest, est._twist_channel
        (
            ra, rb, pa, pb, p00, p01, p11, k0, k1, t_last, twist, r0, r1, r2, still,
            g0, g1, g2, a0, a1, a2, rest_t, at_rest, b0, b1, b2, ch_twist, prev_rest, zeroing,
            ar0, ar1, ar2, acc_count, acc_has, gr0, gr1, gr2, gyr_count, gyr_has,
            acc_reset, gyr_reset,
        ) = self._state.tolist()  # fmt: skip
        roll._angle, roll._bias, pitch._angle, pitch._bias = ra, rb, pa, pb
        roll._p00 = pitch._p00 = p00
        roll._p01 = pitch._p01 = p01
        roll._p11 = pitch._p11 = p11
        roll._k0 = pitch._k0 = k0
        roll._k1 = pitch._k1 = k1
        est._t_last, est._twist = t_last, twist
        est._last_rate = [r0, r1, r2]
        est._base_still = still > 0.0
        est._flags = EstimateFlag.NONE
        est._count += done
        rest._gyr_lp = [g0, g1, g2]
        rest._acc_lp = [a0, a1, a2]
        rest._rest_t = rest_t
        rest.rest = at_rest > 0.0
        rest.bias_radps = [b0, b1, b2]
        channel.twist_rad = ch_twist
        channel._prev_rest = prev_rest > 0.0
        channel._zeroing = zeroing > 0.0
        if stuck._enabled:
            acc, gyr = stuck._acc_run, stuck._gyro_run
            if acc_has > 0.0:
                acc.ref, acc.count = (ar0, ar1, ar2), int(acc_count)
            if gyr_has > 0.0:
                gyr.ref, gyr.count = (gr0, gr1, gr2), int(gyr_count)
            if acc_reset > 0.0:
                stuck._acc_motion.reset()
            if gyr_reset > 0.0:
                stuck._gyro_motion.reset()
        self._supervisor.observe_usable(done)
        self.n_compiled += done


def make_sample_path(
    mode: str,
    estimator: Any,
    supervisor: SafetySupervisor,
    stuck: StuckImuDetector,
) -> SamplePath | None:
    """The compiled sample path of ``estimator.sample_path`` (None: the Python path).

    ``python``, or an estimator other than the paper's: None. ``auto``: compiled where a C
    compiler is found, else None (logged). ``compiled``: RuntimeError without a compiler.
    """
    if mode not in SAMPLE_PATH_MODES:
        raise ValueError(f"sample_path must be one of {SAMPLE_PATH_MODES}, got {mode!r}")
    if mode == "python" or not isinstance(estimator, AttitudeEstimator):
        return None
    if mode == "compiled":
        return SamplePath(estimator, supervisor, stuck)
    try:
        return SamplePath(estimator, supervisor, stuck)
    except RuntimeError as error:
        logger.info("sample path not compiled (%s): Python per sample", error)
        return None
