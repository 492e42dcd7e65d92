"""The compiled tick (``Controller._tick_front``, ``SafetySupervisor.step_values``) is the
reference tick (issue 13).

With ``control.compiled`` and partner following off the controller runs a leaner tick: the
supervisor judges a quiet tick's values (its logic on floats, its products NumPy's) and runs its
own :meth:`~dancempc.safety.SafetySupervisor.step` otherwise; the front advances the self-motion
model in C and the wheel ratios are sums in order (NumPy's products may differ in the last bit).
Pinned here:

- the supervisor, tick sequences that cross every rule's edge (stale and non-finite commands,
  failing statuses, forces near and over the limits, estimator signs, IMU silence, latches and
  their release), against its own ``step``: the same commands and wheels bit for bit, the
  same modes, states, events and stop counts, the same state after every tick;
- whole closed-loop runs (paper and MPC, faults that trip the supervisor), ``control.compiled``
  against ``python``: every logged column at 1e-12, every text column equal.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import jit, safety
from dancempc.config import DriveConfig, SafetyConfig
from dancempc.correctors.status import SolverStatus
from dancempc.robot.drive import Drive, rotation_world_to_body
from tests.conftest import assert_same_log

DT = 0.02
SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0]
small = st.floats(-3.0, 3.0)  # the limits: 0.8 m/s, 2 rad/s (reduced 0.25, 1)
component = st.one_of(small, small, small, small, small, small, st.sampled_from(SPECIAL))
command = st.lists(component, min_size=3, max_size=3)
# the planar force's change [N] each tick of a spec: a walk through the defaults' release
# (20 N), quasi-static (112 N) and transient (280 N) limits, slow enough not to trip the last by
# its rate (the force extrapolated 0.1 s at its rate over one tick); NaN: a non-finite force
force = st.tuples(
    st.sampled_from([0.0, 0.0, 0.0, 4.0, 12.0, 20.0, -8.0, -25.0, -200.0, 300.0, math.nan]),
    st.floats(-math.pi, math.pi),
    st.floats(-5.0, 5.0),
)


def _mostly(quiet: Any, *others: Any) -> st.SearchStrategy[Any]:
    """``quiet`` nine times in ten, else one of ``others`` (most ticks must be quiet ones)."""
    return st.sampled_from([quiet] * 9 * len(others) + list(others))


tick = st.fixed_dictionaries(
    {
        "n": st.integers(1, 8),  # ticks held
        "theta": st.floats(-4.0, 4.0),
        "cmd": command,
        "status": _mostly(
            SolverStatus.SOLVED,
            SolverStatus.NONE,
            SolverStatus.SOLVED_INACCURATE,
            SolverStatus.MAX_ITER,
            "solved",
            "error",
            SolverStatus.TIME_LIMIT,
        ),  # fmt: skip
        "fallback": _mostly("", "shifted_plan", "brake"),
        "force": force,
        "healthy": _mostly(True, False),
        "bias": _mostly((0.0, 0.001), None, (0.0, 0.5), (math.nan, 0.0)),
        "torso": _mostly((0.0, 0.01, -0.02), None, (0.0, 2.0, 0.0)),
        "signs": _mostly((), ("IMU acc frozen",)),
        "flags": _mostly([0, 0], [], [0, 2], [4], [16, 0], [32], [0, 0, 0, 0]),
    }
)


def _config(variant: int) -> SafetyConfig:
    """The defaults, or limits close enough for a short sequence to reach every rule."""
    if variant == 0:
        return SafetyConfig()
    return SafetyConfig(
        watchdog_s=0.06,
        solver_fault_s=0.04 if variant == 1 else 0.1,  # (2: the watchdog trips first)
        quasi_static_time_s=0.06,
        fault_hold_s=0.04,
        fault_stop_s=0.1,
        restart_hold_s=0.04,
        sample_timeout_s=0.04,
        imu_timeout_s=0.1,
        startup_reduced_s=0.1,
        reduced_after_stop_s=0.1,
        quasi_static_yield_speed_mps=None if variant == 1 else 0.05,
        enabled=variant != 3,
    )


def _state(sup: safety.SafetySupervisor) -> tuple[Any, ...]:
    """What a supervisor carries from one tick to the next."""
    latch = sup._latch
    return (
        sup._wheel_prev.tolist(),
        (sup._health.n_samples, sup._health.n_usable, sup._health.flags),
        sup._since_usable_s,
        sup._fault_last_sign_s,
        sup._fault_since_s,
        sup._over_ticks,
        list(sup._f_history),
        sup._stale_ticks,
        sup._solver_fault_ticks,
        None if latch is None else (latch.reason, latch.clear_s, dict(latch.details)),
        sup._release_since_s,
        sup._reduced_until_s,
        set(sup._previous_reasons),
        sup._previous_mode,
        sup.stops,
    )


def _close(a: Any, b: Any) -> bool:
    """The same numbers, bit for bit (the quiet tick's products are NumPy's, as the rules')."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _run_pair(
    ticks: list[dict[str, Any]], variant: int
) -> tuple[safety.SafetySupervisor, safety.SafetySupervisor, int]:
    """Both supervisors through the sequence, checked after each tick; the quiet ticks' count."""
    drive = Drive(DriveConfig())
    ref, fast = (safety.SafetySupervisor(_config(variant), drive, DT) for _ in range(2))
    k, quiet, magnitude = 0, 0, 0.0
    calls, inner = [0], fast.step

    def counted(inp: safety.SafetyInput) -> safety.SafetyDecision:
        calls[0] += 1  # (a tick that is not quiet)
        return inner(inp)

    fast.step = counted  # type: ignore[method-assign]
    for spec in ticks:
        change, direction, torque = spec["force"]
        bias = None if spec["bias"] is None else np.array(spec["bias"])
        torso = None if spec["torso"] is None else np.array(spec["torso"])
        theta = spec["theta"]
        for _ in range(spec["n"]):
            magnitude = min(max(magnitude + change, 0.0), 300.0) if math.isfinite(change) else 0.0
            f = np.array([magnitude * math.cos(direction), magnitude * math.sin(direction), torque])
            if not math.isfinite(change):
                f[0] = change
            for sup in (ref, fast):
                for flag in spec["flags"]:
                    sup.observe_sample(flag)
            t = k * DT
            cmd = np.array(spec["cmd"])
            rot = rotation_world_to_body(theta)
            expected = ref.step(
                safety.SafetyInput(
                    t, theta, cmd, spec["status"], spec["fallback"], f, spec["healthy"], bias,
                    torso, spec["signs"], rot, drive.jacobian_body @ rot,
                )
            )  # fmt: skip
            before = calls[0]
            got = fast.step_values(
                t, theta, cmd.copy(), spec["status"], spec["fallback"], f.copy(),
                spec["healthy"], bias, torso, spec["signs"], rot, drive.jacobian_body @ rot,
            )  # fmt: skip
            quiet += calls[0] == before
            assert _close(got[0], expected.cmd_world), (k, got, expected)
            assert _close(got[1], expected.wheel_cmd_radps), (k, got, expected)
            assert got[2] == expected.mode and got[3] == expected.state, (k, got, expected)
            state_ref, state_fast = _state(ref), _state(fast)
            assert _close(state_fast[0], state_ref[0]), k
            assert state_fast[1:] == state_ref[1:], k
            assert fast.events == ref.events, k
            k += 1
    return ref, fast, quiet


@settings(max_examples=250, deadline=None)
@given(ticks=st.lists(tick, min_size=1, max_size=20), variant=st.integers(0, 3))
def test_step_values_is_step(ticks: list[dict[str, Any]], variant: int) -> None:
    _run_pair(ticks, variant)


def test_sequences_reach_quiet_and_every_rule() -> None:
    """A fixed sequence runs quiet ticks on floats and trips each kind of stop (the test above
    compares both paths, not one path with itself)."""
    base = {
        "n": 1, "theta": 0.4, "cmd": [0.3, -0.2, 0.5], "status": SolverStatus.SOLVED,
        "fallback": "", "force": (0.0, 0.3, 0.1), "healthy": True, "bias": (0.0, 0.001),
        "torso": (0.0, 0.01, 0.0), "signs": (), "flags": [0],
    }  # fmt: skip
    seq = [
        base | {"n": 8},
        base | {"force": (300.0, 0.0, 0.0)},  # transient force
        base | {"n": 6, "force": (-300.0, 0.0, 0.0)},  # released
        base | {"n": 14, "force": (12.0, 1.0, 0.0)},  # quasi-static (over 112 N from the 10th)
        base | {"n": 6, "force": (-300.0, 1.0, 0.0)},
        base | {"n": 7, "status": "error"},  # solver fault
        base | {"n": 6},
        base | {"n": 8, "flags": []},  # IMU silence
        base | {"n": 8},
        base | {"n": 3, "signs": ("IMU acc frozen",)},
        base | {"n": 8, "cmd": [math.nan, 0.0, 0.0]},  # non-finite
        base | {"n": 8, "cmd": [2.0, 0.0, 3.0]},  # the limits, quiet
    ]
    for variant, stop in ((1, "solver_fault"), (2, "watchdog")):
        ref, _fast, quiet = _run_pair(seq, variant)
        assert quiet >= 20, quiet
        reasons = {e.reason for e in ref.events}
        assert {
            "force_transient", "force_quasi_static", stop, "imu_timeout", "estimator_fault",
            "nonfinite_command", "after_stop", "body_speed", "wheel_accel",
        } - reasons == set(), reasons  # fmt: skip


QUIET = {
    "n": 3, "theta": 0.4, "cmd": [0.3, -0.2, 0.5], "status": SolverStatus.SOLVED,
    "fallback": "", "force": (0.0, 0.3, 0.1), "healthy": True, "bias": (0.0, 0.001),
    "torso": (0.0, 0.01, 0.0), "signs": (), "flags": [0],
}  # fmt: skip
ONE_CHANGE = [
    ("cmd", [math.nan, 0.0, 0.0]), ("cmd", [0.0, math.inf, 0.0]), ("cmd", [3.0, 0.0, 0.0]),
    ("cmd", [0.0, 0.0, -5.0]), ("status", "error"), ("status", SolverStatus.MAX_ITER),
    ("status", "Solved "), ("status", SolverStatus.NONE), ("fallback", "shifted_plan"),
    ("force", (math.nan, 0.0, 0.0)), ("force", (300.0, 0.0, 0.0)), ("force", (24.0, 1.0, 0.0)),
    ("healthy", False), ("bias", (0.0, 0.5)), ("bias", (math.nan, 0.0)), ("bias", None),
    ("torso", (0.0, 2.0, 0.0)), ("torso", (math.inf, 0.0, 0.0)), ("torso", None),
    ("signs", ("IMU acc frozen",)), ("flags", []), ("flags", [4]), ("flags", [16, 0]),
    ("flags", [2, 0]), ("flags", [32]), ("n", 1),
]  # fmt: skip


@pytest.mark.parametrize("variant", [0, 1, 2, 3])
@pytest.mark.parametrize(("key", "value"), ONE_CHANGE)
def test_one_change_from_quiet(key: str, value: Any, variant: int) -> None:
    """Quiet ticks, then one input changed for one to six ticks, then quiet again: each
    condition of the quiet tick is met alone (at every setting, also with the supervisor off)."""
    for n in (1, 2, 6):
        change = QUIET | {key: value, "n": n}
        _run_pair([QUIET, change, QUIET | {"n": 8}], variant)


FAULTS = (
    ("experiments/ccl_push.yaml", "mpc"),
    ("experiments/ccl_push.yaml", "paper"),
    ("experiments/faults/shove_300n.yaml", "mpc"),
    ("experiments/faults/solver_nonfinite.yaml", "mpc"),
    ("experiments/faults/stuck_imu.yaml", "paper"),
    ("experiments/faults/nan_bursts.yaml", "mpc"),
)


@pytest.mark.skipif(jit._compiler() is None, reason="no C compiler")
@pytest.mark.parametrize(("path", "mode"), FAULTS)
def test_closed_loop_compiled_tick_is_the_reference(path: str, mode: str) -> None:
    """A whole run's log, ``control.compiled`` (the compiled tick) against ``python``."""
    from dancempc.simulate import run

    base = cfg.load(path).with_updates({"corrector.mode": mode})
    runs = [run(base.with_updates({"control.compiled": c})) for c in ("python", "compiled")]
    assert_same_log(*runs)
