"""A control tick's IMU samples in one C call (issue 13).

The paper estimator, its rest detector and twist channel, and the stuck-IMU detector.

:meth:`Controller.observe <dancempc.controller.Controller.observe>` runs, per IMU sample,
:meth:`AttitudeEstimator.update_values <dancempc.estimation.AttitudeEstimator.update_values>`,
the supervisor's sample count and
:meth:`StuckImuDetector.observe_values <dancempc.detectors.StuckImuDetector.observe_values>`:
~12 us of Python per sample, four samples a tick at 200 Hz / 50 Hz. With
``control.compiled: compiled`` (or ``auto`` where a C compiler is found) the controller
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
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from dancempc.detectors import StuckImuDetector
from dancempc.estimation import BASE_STILL_EPS, AttitudeEstimator, EstimateFlag
from dancempc.floats import FLOAT64
from dancempc.jit import built, load_checked
from dancempc.safety import SafetySupervisor

__all__ = ["SamplePath", "make_sample_path"]

logger = logging.getLogger(__name__)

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
_N_STATE, _N_CONST, _N_ROW = len(_S_NAMES), 27, 11
_ACC_RESET, _GYR_RESET = _S_NAMES.index("acc_reset"), _S_NAMES.index("gyr_reset")
_K0, _TWIST, _ACC_REF = _S_NAMES.index("k0"), _S_NAMES.index("twist"), _S_NAMES.index("acc_ref0")


def _library() -> Any:
    """The compiled sample path (built once, cached like the tick map); RuntimeError if not."""
    dll = load_checked(
        "dancempc_sample_path", _SOURCE, _FLAGS, "dmpc_samples_layout", (_N_STATE, _N_CONST, _N_ROW)
    )
    run = dll.dmpc_samples_run
    run.restype = ctypes.c_int
    run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
    return dll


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
        self._rows: list[float] = []
        """The buffered samples' numbers, row after row (:meth:`add`'s arguments, in order): a
        list (its ``extend`` costs a quarter of an ``array``'s), an array at :meth:`flush`."""
        self._n = 0
        self._state = np.zeros(_N_STATE)
        self._consts = self._constants()
        self._run = dll.dmpc_samples_run
        self._addresses = (self._state.ctypes.data, self._consts.ctypes.data)
        self._owned = False
        """The state vector holds the state (:meth:`sync` copies the rest back)."""
        self._done = 0
        """Samples the C code ran since the state vector was filled (:meth:`_pack`)."""
        self.n_compiled = 0
        """Samples the C code ran so far (the others ran through the Python code)."""

    def set_gyro_offset(self, offset: tuple[float, float, float]) -> None:
        """The gyro offset the samples' gyro is corrected by (``Controller``'s calibration)."""
        self.flush()
        self._consts[_N_CONST - 3 :] = offset
        self._offset = offset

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
            BASE_STILL_EPS, 0.0, 0.0, 0.0,
        ]  # fmt: skip
        assert len(values) == _N_CONST
        self._offset = (0.0, 0.0, 0.0)
        return np.array(values, dtype=float)

    @property
    def pending(self) -> int:
        """Samples buffered, not yet run."""
        return self._n

    def add(
        self,
        t_s: float,
        gyro: list[float],
        acc: list[float],
        yaw_rate: float,
        base_accel: list[float],
    ) -> None:
        """Buffer one sample, as floats.

        Its timestamp [s], gyro as read [rad/s] (:meth:`set_gyro_offset` is subtracted),
        specific force [m/s^2], the base's yaw rate [rad/s] and body acceleration (3).
        """
        if self._n == self._capacity:
            self.flush()
        self._rows.extend((t_s, *gyro, *acc, yaw_rate, *base_accel))
        self._n += 1

    def add_sample(self, sample: Any) -> bool:
        """:meth:`add` of an ``ImuSample`` whose vectors are float64 (3,) arrays; else False.

        (``Controller.observe``'s one call per sample: the checks and the floats here.)
        """
        g, a, b = sample.gyro_radps, sample.acc_mps2, sample.base_accel_body_mps2
        if not (
            type(g) is np.ndarray
            and type(a) is np.ndarray
            and type(b) is np.ndarray
            and g.dtype is FLOAT64
            and a.dtype is FLOAT64
            and b.dtype is FLOAT64
            and g.shape == (3,)
            and a.shape == (3,)
            and b.shape == (3,)
        ):
            return False
        t_s, yaw = float(sample.t_s), float(sample.base_yaw_rate_radps)
        if self._n == self._capacity:
            self.flush()
        self._rows.extend((t_s, *g.tolist(), *a.tolist(), yaw, *b.tolist()))
        self._n += 1
        return True

    def flush(self) -> None:
        """Run the buffered samples (C for the usual ones, Python for the others), in order."""
        n = self._n
        if not n:
            return
        rows = array("d", self._rows)
        address = rows.buffer_info()[0]
        i = 0
        try:
            while i < n:
                if not self._owned:
                    if not self._ready():  # (the first samples)
                        self._python(rows, i)
                        i += 1
                        continue
                    self._pack()
                    self._owned = True
                done = int(self._run(*self._addresses, address + i * 8 * _N_ROW, n - i))
                if done:
                    self._publish(done)
                    i += done
                if i < n:  # a sample that needs a flag: the Python code's, on its objects
                    self.sync()
                    self._python(rows, i)
                    i += 1
        finally:
            self._n = 0
            del self._rows[:]

    def sync(self) -> None:
        """Copy the whole state back into the Python objects (they own it again).

        After a :meth:`flush` the objects hold what a tick reads (the angles, biases and
        covariances, the twist, the stuck detector's runs); the rest (the rest detector, the
        twist channel's flags, the timestamp, ...) stays in the state vector until this.
        ``Controller.estimator`` calls it: read the estimator through it.
        """
        if self._owned:
            self._unpack()
            self._owned = False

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

    def _python(self, rows: array, i: int) -> None:
        """Sample ``i`` through the Python code (``Controller.observe``'s calls)."""
        t_s, gx, gy, gz, ax, ay, az, yaw, bx, by, bz = rows[i * _N_ROW : (i + 1) * _N_ROW]
        ox, oy, oz = self._offset
        flags = self._estimator.update_values(
            t_s, gx - ox, gy - oy, gz - oz, ax, ay, az, yaw, (bx, by, bz)
        )
        self._supervisor.observe_sample(flags)
        self._stuck.observe_values(ax, ay, az, gx, gy, gz)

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
        self._done = 0

    def _publish(self, done: int) -> None:
        """After ``done`` samples in C: what a tick reads, into the objects."""
        est, stuck = self._estimator, self._stuck
        roll, pitch = est._roll, est._pitch
        state = self._state
        ra, rb, pa, pb, p00, p01, p11 = state[:7].tolist()
        roll._angle, roll._bias, pitch._angle, pitch._bias = ra, rb, pa, pb
        roll._p00 = pitch._p00 = p00
        roll._p01 = pitch._p01 = p01
        roll._p11 = pitch._p11 = p11
        est._twist = float(state[_TWIST])
        if stuck._enabled:
            self._publish_runs()
        self._supervisor.observe_usable(done)
        self.n_compiled += done
        self._done += done

    def _publish_runs(self) -> None:
        """The stuck detector's runs (its tick reads them), their motion reset if one began."""
        stuck, state = self._stuck, self._state
        acc, gyr = stuck._acc_run, stuck._gyro_run
        (
            ar0, ar1, ar2, acc_count, acc_has, gr0, gr1, gr2, gyr_count, gyr_has,
            acc_reset, gyr_reset,
        ) = state[_ACC_REF:].tolist()  # fmt: skip
        if acc_has > 0.0:
            acc.ref, acc.count = (ar0, ar1, ar2), int(acc_count)
        if gyr_has > 0.0:
            gyr.ref, gyr.count = (gr0, gr1, gr2), int(gyr_count)
        if acc_reset > 0.0:
            stuck._acc_motion.reset()
        if gyr_reset > 0.0:
            stuck._gyro_motion.reset()
        state[_ACC_RESET] = state[_GYR_RESET] = 0.0

    def _unpack(self) -> None:
        """The rest of the state (:meth:`_publish` wrote what a tick reads)."""
        est = self._estimator
        rest, channel = est._rest, est._twist_channel
        (
            k0, k1, t_last, _, r0, r1, r2, still,
            g0, g1, g2, a0, a1, a2, rest_t, at_rest, b0, b1, b2, ch_twist, prev_rest, zeroing,
        ) = self._state[_K0:_ACC_REF].tolist()  # fmt: skip
        est._roll._k0 = est._pitch._k0 = k0
        est._roll._k1 = est._pitch._k1 = k1
        est._t_last = t_last
        est._last_rate = [r0, r1, r2]
        est._base_still = still > 0.0
        if self._done:
            est._flags = EstimateFlag.NONE
            est._count += self._done
        rest._gyr_lp = [g0, g1, g2]
        rest._acc_lp = [a0, a1, a2]
        rest._rest_t = rest_t
        rest.rest = at_rest > 0.0
        rest.bias_radps = [b0, b1, b2]
        channel.twist_rad = ch_twist
        channel._prev_rest = prev_rest > 0.0
        channel._zeroing = zeroing > 0.0


def make_sample_path(
    mode: str,
    estimator: Any,
    supervisor: SafetySupervisor,
    stuck: StuckImuDetector,
) -> SamplePath | None:
    """The compiled sample path of ``control.compiled`` (None: the Python path).

    ``python``, or an estimator other than the paper's: None. ``auto``: compiled where a C
    compiler is found, else None (logged). ``compiled``: RuntimeError without a compiler.
    """
    if not isinstance(estimator, AttitudeEstimator):
        built(mode, lambda: None, "the sample path")  # (checks the mode)
        return None
    return built(mode, lambda: SamplePath(estimator, supervisor, stuck), "the sample path")
