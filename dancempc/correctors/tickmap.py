"""The MPC corrector's per-tick arithmetic as one CasADi function, optionally compiled to C.

Every tick :class:`~dancempc.correctors.mpc.MpcCorrector` turns its inputs (pose, velocity, the
accepted offset, the human velocity and flags, the reference over the horizon, the previous wheel
speeds and input, ...) into the QP's data (``q``, the bounds ``l``, ``u`` and, where they vary,
the nonzeros of ``A``). In NumPy that is ~45 small-array operations of 1-25 us each: most of a
step's time. :class:`TickMap` writes the same arithmetic once with CasADi symbols — the heading
frame, the offset's prediction (integrated on the active axes, decayed on the released ones),
the heading wrap, the partner's pull, the blend of eq. (8), the reduced parameters ``R`` and the
form's affine (or buffered) map ``R -> (q, l, u, A)`` — and evaluates it with one call:

- ``compiled``: CasADi generates C for it; the system C compiler (``cc``, or ``$CC``) builds a
  shared library once, kept in a cache keyed by a hash of the generated source
  (``$DANCEMPC_JIT_DIR``, else ``$XDG_CACHE_HOME/dancempc/jit``, else ``~/.cache/dancempc/jit``),
  loaded with :func:`casadi.external`;
- ``casadi``: CasADi's SX virtual machine on the same function (no compiler needed).

Both are called through :meth:`casadi.Function.buffer` (no DM conversion): the inputs are one
preallocated float vector, the outputs land in the QP form's own arrays. The results agree with
the NumPy path to rounding (the operations are the same; a BLAS may fuse multiply-adds
differently): tests/test_tickmap.py checks ``1e-12`` on random inputs.

Layout of the raw input (``TickMap.fields``; all world frame unless said otherwise):
``pose`` (3) x, y [m], theta [rad]; ``v0`` (3) velocity of the prediction's start [m/s, rad/s];
``offset`` (3) accepted offset before this tick's update (the map updates it, as
:meth:`~dancempc.correctors.mpc.MpcCorrector._update_offset` does, into ``offset_out``);
``kappa`` (3) blend factors;
``q_human`` (3) human velocity; ``ref_pose``, ``ref_vel`` (3 (N + 1)) reference at the tick and
its N stages, stage-major; ``wheel_prev`` (n_wheels) [rad/s]; ``u_prev`` (3) input applied last
tick; ``speed_limit`` (1) [m/s]; with heading ``plan``: ``theta_lin`` (N) relative to theta
and ``theta_from_ref`` (1: use the reference's heading errors instead); with a partner objective:
``partner`` (5) offset x, y [m], velocity x, y [m/s], share of the position weight;
with a torso model: ``torso`` (n_torso).
"""

from __future__ import annotations

import ctypes
import logging
import math
from pathlib import Path
from typing import Any, get_args

import casadi as ca
import numpy as np

from dancempc.config import TickMapMode
from dancempc.correctors.affine import CompiledAffine
from dancempc.correctors.qp import NU, MpcQp, QpParams, _QpForm
from dancempc.jit import compile_source, jit_directory

__all__ = ["TICK_MAP_MODES", "TickMap", "compile_source", "jit_directory"]

logger = logging.getLogger(__name__)

TICK_MAP_MODES: tuple[str, ...] = get_args(TickMapMode)
"""How the corrector evaluates its per-tick arithmetic (``solver.tick_map``)."""


def compile_function(fun: ca.Function, directory: Path | None = None) -> ca.Function:
    """``fun`` as C, compiled once into ``directory`` (cached by source hash), loaded.

    Raises RuntimeError if no C compiler is found or the compiler fails.
    """
    return _compile(fun, directory)[0]


def _compile(fun: ca.Function, directory: Path | None = None) -> tuple[ca.Function, Path]:
    """:func:`compile_function` and the shared library it loaded."""
    name = fun.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False, "casadi_real": "double"})
    gen.add(fun)
    # -O1: straight-line code, as fast as -O2 here and compiled in half the time
    lib = compile_source(name, gen.dump(), ("-O1",), directory)
    return ca.external(name, str(lib)), lib


class CCall(ctypes.Structure):
    """A compiled CasADi function's C entry point bound to arrays (``dmpc_casadi_call``).

    ``fn(arg, res, iw, w, 0)`` is the generated code's own signature; ``arg``/``res`` hold the
    arrays' addresses (then the generated code's scratch slots), ``iw``/``w`` its work arrays.
    A C caller (:mod:`~dancempc.correctors.backends.daqp_native`) evaluates it with the same
    code, on the same arrays, as :meth:`casadi.Function.buffer` does.
    """

    _fields_ = [
        ("fn", ctypes.c_void_p),
        ("arg", ctypes.c_void_p),
        ("res", ctypes.c_void_p),
        ("iw", ctypes.c_void_p),
        ("w", ctypes.c_void_p),
    ]


def c_call(
    library: Path, name: str, args: list[np.ndarray], results: list[np.ndarray]
) -> tuple[CCall, tuple[Any, ...]]:
    """A :class:`CCall` of the generated function ``name`` in ``library`` on these arrays.

    Returns it and what must stay alive while it is used (the library and the work arrays).
    The arrays must be C-contiguous float64, each of its argument's or result's size.
    """
    for arr in (*args, *results):
        if arr.dtype != np.float64 or not arr.flags.c_contiguous:
            raise ValueError(f"{name}: its arrays must be C-contiguous float64")
    dll = ctypes.CDLL(str(library))
    sizes = [ctypes.c_longlong(0) for _ in range(4)]
    work = getattr(dll, f"{name}_work")
    if work(*(ctypes.byref(v) for v in sizes)) != 0:
        raise RuntimeError(f"{name}_work failed")
    n_arg, n_res, n_iw, n_w = (max(int(v.value), 1) for v in sizes)
    if len(args) > n_arg or len(results) > n_res:
        raise ValueError(f"{name}: {len(args)} arguments, {len(results)} results do not fit")
    arg = (ctypes.c_void_p * n_arg)(*(a.ctypes.data for a in args))
    res = (ctypes.c_void_p * n_res)(*(r.ctypes.data for r in results))
    iw = np.zeros(n_iw, dtype=np.int64)
    w = np.zeros(n_w)
    fn = ctypes.cast(getattr(dll, name), ctypes.c_void_p).value
    call = CCall(fn, ctypes.addressof(arg), ctypes.addressof(res), iw.ctypes.data, w.ctypes.data)
    return call, (dll, arg, res, iw, w, *args, *results)


def _check_mode(owner: str, mode: str) -> None:
    if mode not in ("compiled", "casadi"):
        raise ValueError(f"{owner} mode must be 'compiled' or 'casadi', got {mode!r}")


def bind(
    fun: ca.Function, mode: str, args: list[np.ndarray], results: list[np.ndarray]
) -> tuple[ca.Function, Any, Any, Path | None]:
    """``fun`` (compiled if ``mode`` is ``"compiled"``) through a buffer bound to the arrays.

    Returns the function, its buffer (which must live as long as the arrays are used), the
    evaluation callable that reads ``args`` and writes ``results`` in place, and the compiled
    library (None in ``casadi`` mode).
    """
    lib = None
    if mode == "compiled":
        fun, lib = _compile(fun)
    buf: Any
    buf, evaluate = fun.buffer()
    for i, arr in enumerate(args):
        buf.set_arg(i, memoryview(arr))  # type: ignore[arg-type]
    for i, arr in enumerate(results):
        buf.set_res(i, memoryview(arr))  # type: ignore[arg-type]
    return fun, buf, evaluate, lib


class _CompiledCall:
    """What :class:`TickMap` and :class:`StepTail` share: their function bound to arrays."""

    function: ca.Function
    library: Path | None
    _args: list[np.ndarray]
    _results: list[np.ndarray]

    def c_call(self) -> tuple[CCall, tuple[Any, ...]] | None:
        """The evaluation as a C entry point on the same arrays (None unless compiled)."""
        if self.library is None:
            return None
        return c_call(self.library, self.function.name(), self._args, self._results)


class TickMap(_CompiledCall):
    """Raw tick inputs -> (full parameters P, reduced R, the form's varying data), one call.

    Parameters
    ----------
    qp, form
        The corrector's QP and the form its backend solves, or None: then the map ends at the
        parameters (``P``, ``R``) and the backend updates its forms from ``R`` itself.
    dt_s, tau_s
        Control period and the offset's recovery time constant (0: kept for ever) [s].
    decay
        (N,) the offset's decay factors ``exp(-k dt / tau)`` at stages 1..N (the corrector's
        own numbers), or None without a decay.
    offset_model
        ``"mpc"`` (offsets predicted over the horizon) or ``"paper"`` (eq. 15: held).
    partner
        The interaction-force objective is on (a ``partner`` field).
    mode
        ``"compiled"`` or ``"casadi"`` (see the module docstring).
    """

    affine_in_c = True
    """Compiled mode: the form's affine map by :class:`CompiledAffine` (False: inside the
    generated function, as before session 12; the same bits; ``benchmarks/step_ab.py``'s
    ``/map`` variants compare the two)."""

    def __init__(
        self,
        qp: MpcQp,
        form: _QpForm | None,
        dt_s: float,
        decay: np.ndarray | None,
        tau_s: float,
        offset_model: str,
        partner: bool,
        mode: str = "compiled",
    ) -> None:
        _check_mode("TickMap", mode)
        self.qp, self.form, self.mode = qp, form, mode
        N, nw = qp.N, qp.n_wheels
        self.N = N
        fields: list[tuple[str, int]] = [
            ("pose", 3),
            ("v0", 3),
            ("offset", 3),
            ("kappa", 3),
            ("q_human", 3),
            ("ref_pose", 3 * (N + 1)),
            ("ref_vel", 3 * (N + 1)),
            ("wheel_prev", nw),
            ("u_prev", NU),
            ("speed_limit", 1),
        ]
        if qp.heading == "plan":
            fields += [("theta_lin", N), ("theta_from_ref", 1)]
        if partner:
            fields.append(("partner", 5))
        if qp.n_torso:
            fields.append(("torso", qp.n_torso))
        self.fields = fields
        self.slices: dict[str, slice] = {}
        i = 0
        for name, size in fields:
            self.slices[name] = slice(i, i + size)
            i += size
        self.n_raw = i
        self.raw = np.zeros(self.n_raw)
        """The input buffer: write the fields into it, then call :meth:`evaluate`."""
        # The numbers of a configuration (period, decay factors, the form's affine map) are
        # inputs, not constants of the generated code: the compiled library depends only on the
        # problem's structure (horizon, wheels, heading, partner, torso, floor, sparsity) and is
        # shared by every configuration of that structure.
        parts: list[np.ndarray] = [
            np.array([dt_s, tau_s if tau_s > 0.0 else 1.0]),
            dt_s * np.arange(1, N + 1),
        ]
        if decay is not None:
            parts.append(np.asarray(decay, dtype=float))
        # the accepted offset's decay over one tick (MpcCorrector's own number)
        parts.append(np.array([math.exp(-dt_s / tau_s) if tau_s > 0.0 else 1.0]))
        consts = np.concatenate(parts)
        self._consts = consts
        raw = ca.SX.sym("raw", self.n_raw)
        k_sx = ca.SX.sym("consts", consts.size)
        f = {name: raw[s] for name, s in self.slices.items()}
        P, R, offset_out = self._symbolic(f, k_sx, decay is not None, offset_model, partner)
        # the tick's own arithmetic (a few hundred scalar operations) as SX; the form's map
        # R -> (q, l, u) as one sparse matrix-vector product (MX: a loop over its nonzeros)
        params = ca.Function("dancempc_tick_params", [raw, k_sx], [P, R, offset_out])
        raw_mx = ca.MX.sym("raw", self.n_raw)
        k_mx = ca.MX.sym("consts", consts.size)
        P_mx, R_mx, offset_mx = params(raw_mx, k_mx)
        # compiled: the form's affine map J R + c by CompiledAffine after the map (the same
        # bits, a third of the time at N = 100); the SX machine keeps it in the function
        self.affine: CompiledAffine | None = None
        """The form's affine map, evaluated after the function (compiled mode), or None."""
        external = mode == "compiled" and self.affine_in_c
        if form is not None:
            outputs, self._targets, data, data_mx = self._form_outputs(R_mx, external)
        else:  # the backend updates its own forms from R
            outputs, self._targets, data, data_mx = [], [], [], []
        self._data = data
        self.P = np.zeros(qp.n_p)
        """Full parameter vector of the last evaluation (:meth:`params`)."""
        self.R = form.r if form is not None else np.zeros(qp.n_r)
        """Reduced parameter vector of the last evaluation (the form's own ``r`` with a form)."""
        self.offset_out = np.zeros(6)
        """The accepted offset after this tick's update (3) and the reference pose now shifted
        by it (3), world frame, of the last evaluation."""
        fun = ca.Function(
            "dancempc_tick_map", [raw_mx, k_mx, *data_mx], [P_mx, R_mx, offset_mx, *outputs]
        )
        self._args = [self.raw, self._consts, *self._data]
        self._results = [self.P, self.R, self.offset_out, *self._targets]
        self.function, self._buf, self._eval, self.library = bind(
            fun, mode, self._args, self._results
        )
        if external and form is not None and form._aff_J is not None:
            assert form._aff_c is not None
            self.affine = CompiledAffine(form._aff_J, form._aff_c, self.R, form._aff_out)

    # --------------------------------------------------------------------------- symbols
    def _symbolic(
        self,
        f: dict[str, ca.SX],
        k_sx: ca.SX,
        decays: bool,
        offset_model: str,
        partner: bool,
    ) -> tuple[ca.SX, ca.SX, ca.SX]:
        qp, N = self.qp, self.N
        dt, tau = k_sx[0], k_sx[1]
        times = k_sx[2 : 2 + N]
        decay = k_sx[2 + N : 2 + 2 * N] if decays else None
        offset_decay = k_sx[k_sx.numel() - 1]
        pose = f["pose"]
        theta0 = pose[2]
        c, s = ca.cos(theta0), ca.sin(theta0)

        def rot(v: Any) -> ca.SX:  # world -> heading frame, column by column (3 x n)
            return ca.vertcat(c * v[0, :] + s * v[1, :], -s * v[0, :] + c * v[1, :], v[2, :])

        def unrot(v: Any) -> ca.SX:  # heading -> world frame (a 3-vector)
            return ca.vertcat(c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

        def rot2(v: Any) -> ca.SX:  # the same for (x, y) rows only
            return ca.vertcat(c * v[0, :] + s * v[1, :], -s * v[0, :] + c * v[1, :])

        def cols(v: Any) -> ca.SX:  # a 3-vector held over the N stages (3 x N)
            return ca.repmat(v, 1, N)

        # stage-major matrices: column k = stage k (whole-matrix operations keep the build fast)
        ref_pose = ca.reshape(f["ref_pose"], 3, N + 1)
        ref_vel = ca.reshape(f["ref_vel"], 3, N + 1)
        kappa, q_h = f["kappa"], f["q_human"]
        # This tick's update of the accepted offset (MpcCorrector._update_offset, the same
        # operations): on the active body axes it grows by dt kappa (q_human - v_des), the
        # released ones decay; with every axis released a uniform decay in the world frame.
        before = f["offset"]
        before_h = rot(before)
        grown = before_h + (dt * kappa) * rot(q_h - ref_vel[:, 0])
        kept = ca.if_else(kappa > 0.0, grown, before_h * offset_decay)
        any_active = ca.logic_or(ca.logic_or(kappa[0] > 0.0, kappa[1] > 0.0), kappa[2] > 0.0)
        offset = ca.if_else(any_active, unrot(kept), before * offset_decay)
        offset_out = ca.vertcat(offset, ref_pose[:, 0] + offset)
        offset_h = rot(offset)
        if offset_model == "paper":
            offsets = cols(offset_h)
            rates = ca.SX.zeros(3, N)
        else:
            steps = cols(dt * kappa) * rot(cols(q_h) - ref_vel[:, 0:N])
            running = [steps[:, 0]]
            for k in range(1, N):  # a running sum, in the order of numpy's cumsum
                running.append(running[-1] + steps[:, k])
            integrated = cols(offset_h) + ca.horzcat(*running)
            if decay is not None:
                decayed = ca.mtimes(offset_h, decay.T)  # offset_h[j] * decay[k], one product each
                rate = -decayed / tau
            else:
                decayed, rate = cols(offset_h), ca.SX.zeros(3, N)
            active = cols(kappa > 0.0)
            offsets = ca.if_else(active, integrated, decayed)
            rates = ca.if_else(active, ca.SX.zeros(3, N), rate)
        xy = rot2(ref_pose[0:2, 1:] - ca.repmat(pose[0:2], 1, N)) + offsets[0:2, :]
        dth = ref_pose[2, 1:] + offsets[2, :] - theta0
        two_pi = 2.0 * math.pi
        dth = dth - two_pi * ca.floor(dth[0, 0] / two_pi + 0.5)
        if partner:
            pr = f["partner"]
            p = ca.repmat(pr[0:2], 1, N) + ca.mtimes(pr[2:4], times.T)
            xy = xy + pr[4] * (rot2(p) - xy)
        pose_ref = ca.vec(ca.vertcat(xy, dth))
        x0 = ca.vertcat(ca.SX.zeros(3), rot(f["v0"]))
        v_des_m = rot(ref_vel[:, 1:]) + rates
        v_human_m = cols(rot(q_h))
        kappa_m = cols(kappa)
        v_des = ca.vec(v_des_m)
        v_human = ca.vec(v_human_m)
        v_tgt = ca.vec((1.0 - kappa_m) * v_des_m + kappa_m * v_human_m)
        tail: list[ca.SX] = []
        if qp.heading == "plan":
            from_ref = ca.vertcat(0.0, dth[0, 0 : N - 1].T)
            tail.append(ca.if_else(f["theta_from_ref"][0] > 0.0, from_ref, f["theta_lin"]))
        tail += [f["wheel_prev"], rot(f["u_prev"]), f["speed_limit"]]
        if qp.has_floor:
            tail.append(ca.vertcat(pose[0], pose[1], c, s))
        if qp.n_torso:
            tail.append(f["torso"])
        P = ca.vertcat(x0, pose_ref, v_des, v_human, kappa, *tail)
        R = ca.vertcat(x0, pose_ref, v_tgt, *tail)
        assert int(P.numel()) == qp.n_p and int(R.numel()) == qp.n_r
        return P, R, offset_out

    def _form_outputs(
        self, R: ca.MX, external: bool = False
    ) -> tuple[list[ca.MX], list[np.ndarray], list[np.ndarray], list[ca.MX]]:
        """The form's varying data as expressions of ``R``, and where they go.

        Also the arrays they are written to and the numeric inputs they need (the affine map's
        nonzeros and constant) with their symbols. ``external``: without the affine map (a
        :class:`~dancempc.correctors.affine.CompiledAffine` evaluates it).
        """
        form = self.form
        assert form is not None
        outputs: list[ca.MX] = []
        targets: list[np.ndarray] = []
        data: list[np.ndarray] = []
        data_mx: list[ca.MX] = []
        if form._aff_J is not None and form._aff_c is not None and not external:
            J = form._aff_J.tocsc()
            J.sort_indices()
            sparsity = ca.Sparsity(J.shape[0], J.shape[1], J.indptr.tolist(), J.indices.tolist())
            J_mx = ca.MX.sym("J", sparsity)
            c_mx = ca.MX.sym("c", J.shape[0])
            outputs.append(ca.mtimes(J_mx, R) + c_mx)
            targets.append(form._aff_out)
            data += [np.ascontiguousarray(J.data, dtype=float), form._aff_c.copy()]
            data_mx += [J_mx, c_mx]
        if form._buffered_fun is not None:
            called = form._buffered_fun(R)
            exprs = list(called) if isinstance(called, tuple | list) else [called]
            for key, expr in zip(form._buffered_keys, exprs, strict=True):
                outputs.append(expr)
                targets.append(getattr(form, key))
        return outputs, targets, data, data_mx

    # ------------------------------------------------------------------------------ calls
    def evaluate(self) -> None:
        """Evaluate the raw buffer into ``P``, the form's ``r`` and its varying data."""
        self._eval()
        if self.affine is not None:
            self.affine()

    def params(self) -> QpParams:
        """The last evaluation's parameters, as :meth:`MpcCorrector._params` makes them."""
        return self.qp.unpack_full(self.P.copy())


class StepTail(_CompiledCall):
    """A solved tick's command through the wheel guard, as one CasADi call (like :class:`TickMap`).

    From the first input ``u0`` (heading frame) of an accepted solve: the command
    ``rot.T (v0 + dt u0)``, the guard of :meth:`MpcCorrector._guard` (wheel speeds scaled to
    their limit, then their change to the acceleration limit), the command of the guarded wheel
    speeds, the applied input, the two limit ratios and the self-motion torso state. The raw
    input: ``u0`` (3), ``v0_h`` (3) the prediction's start velocity (heading frame), ``theta``
    (1), ``wheel_prev`` (n_wheels), ``cmd_prev`` (3), ``torso`` (n_torso). Outputs: ``cmd``
    (3), ``wheel`` (n_wheels), ``u`` (3), ``ratios`` (3: clipped 0/1, speed ratio, acceleration
    ratio), ``torso`` (n_torso). The numbers (Jacobian, its pseudo-inverse, limits, period,
    torso model) are inputs, so one library serves every drive of the same shape.
    """

    def __init__(
        self,
        jacobian: np.ndarray,
        jacobian_pinv: np.ndarray,
        wheel_speed_max: float,
        wheel_step_max: float,
        dt_s: float,
        torso: tuple[np.ndarray, np.ndarray] | None,
        mode: str = "compiled",
    ) -> None:
        _check_mode("StepTail", mode)
        self.mode = mode
        nw = int(jacobian.shape[0])
        nt = 0 if torso is None else int(torso[0].shape[0])
        self.n_wheels, self.n_torso = nw, nt
        self.raw = np.zeros(3 + 3 + 1 + nw + 3 + nt)
        consts = [
            np.asarray(jacobian, float).ravel(order="F"),
            np.asarray(jacobian_pinv, float).ravel(order="F"),
            np.array([wheel_speed_max, wheel_step_max, dt_s]),
        ]
        if torso is not None:
            consts += [np.asarray(torso[0], float).ravel(order="F")]
            consts += [np.asarray(torso[1], float).ravel(order="F")]
        self._consts = np.concatenate(consts)
        raw = ca.SX.sym("raw", self.raw.size)
        k = ca.SX.sym("consts", self._consts.size)
        u0, v0h, theta = raw[0:3], raw[3:6], raw[6]
        wheel_prev = raw[7 : 7 + nw]
        cmd_prev = raw[7 + nw : 10 + nw]
        torso_x = raw[10 + nw :]
        J = ca.reshape(k[0 : 3 * nw], nw, 3)
        J_pinv = ca.reshape(k[3 * nw : 6 * nw], 3, nw)
        w_max, a_step, dt = k[6 * nw], k[6 * nw + 1], k[6 * nw + 2]
        c, s = ca.cos(theta), ca.sin(theta)

        def to_body(v: Any) -> ca.SX:
            return ca.vertcat(c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])

        def to_world(v: Any) -> ca.SX:
            return ca.vertcat(c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

        cmd = to_world(v0h + dt * u0)
        wheel = ca.mtimes(J, to_body(cmd))
        peak = ca.mmax(ca.fabs(wheel))
        over_speed = peak > w_max * (1.0 + 1e-12)
        wheel = ca.if_else(over_speed, wheel * (w_max / peak), wheel)
        delta = wheel - wheel_prev
        peak = ca.mmax(ca.fabs(delta))
        over_accel = peak > a_step * (1.0 + 1e-12)
        wheel = ca.if_else(over_accel, wheel_prev + delta * (a_step / peak), wheel)
        clipped = ca.logic_or(over_speed, over_accel)
        cmd_out = to_world(ca.mtimes(J_pinv, wheel))
        u = (cmd_out - cmd_prev) / dt
        ratios = ca.vertcat(
            clipped, ca.mmax(ca.fabs(wheel)) / w_max, ca.mmax(ca.fabs(wheel - wheel_prev)) / a_step
        )
        outs = [cmd_out, wheel, u, ratios]
        self.cmd, self.wheel, self.u, self.ratios = (
            np.zeros(3),
            np.zeros(nw),
            np.zeros(3),
            np.zeros(3),
        )
        self.torso = np.zeros(nt)
        if nt:
            i = 6 * nw + 3
            a_d = ca.reshape(k[i : i + nt * nt], nt, nt)
            b_d = ca.reshape(k[i + nt * nt : i + nt * nt + nt * 3], nt, 3)
            outs.append(ca.mtimes(a_d, torso_x) + ca.mtimes(b_d, to_body(u)))
        fun = ca.Function("dancempc_step_tail", [raw, k], outs)
        targets = [self.cmd, self.wheel, self.u, self.ratios] + ([self.torso] if nt else [])
        self._args, self._results = [self.raw, self._consts], targets
        self.function, self._buf, self._eval, self.library = bind(fun, mode, self._args, targets)

    def evaluate(self) -> None:
        """Evaluate the raw buffer into ``cmd``, ``wheel``, ``u``, ``ratios``, ``torso``."""
        self._eval()
