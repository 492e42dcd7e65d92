"""Fault scenarios (experiments/faults/*.yaml) in both modes, and interrupted runs.

Each scenario states in its ``expect`` block what must hold; :func:`check_expect` reads it. Every
scenario also gets the invariants that hold for any run: the commands reaching the drive are
finite and within the wheel speed and acceleration limits, within the body speed limit of the
supervisor's mode, a stop brakes at exactly the maximum deceleration, and the run directory is
written complete.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from dancempc import config as cfg
from dancempc import metrics, rundir, simulate
from dancempc.robot.drive import Drive, rotation_world_to_body
from dancempc.safety import parse_state

REPO = Path(__file__).resolve().parents[1]
FAULTS = sorted((REPO / "experiments" / "faults").glob("*.yaml"))
TOL = 1e-9
"""Relative tolerance on a limit (the supervisor keeps a 1e-9 margin)."""


@cache
def fault_run(name: str, mode: str) -> Any:
    """Run one fault scenario once per session in one mode."""
    config = cfg.load(REPO / "experiments" / "faults" / f"{name}.yaml")
    return simulate.run(config.with_updates({"corrector.mode": mode}))


def wheel_commands(run: Any) -> np.ndarray:
    """(n, n_wheels) wheel speeds the drive was commanded at each tick [rad/s]."""
    drive = Drive(run.config.drive)
    cmd = np.column_stack([run["vx_cmd_mps"], run["vy_cmd_mps"], run["omega_cmd_radps"]])
    return np.array(
        [drive.jacobian_world(th) @ c for th, c in zip(run["theta_rad"], cmd, strict=True)]
    )


def modes_and_reasons(run: Any) -> tuple[list[str], list[set[str]]]:
    parsed = [parse_state(s) for s in run["safety_state"]]
    return [m for m, _ in parsed], [set(r) for _, r in parsed]


def check_invariants(run: Any) -> None:
    """What holds in every run: finite, wheel limits, body limits per mode, max-decel stops."""
    config = run.config
    safety = config.safety
    drive = Drive(config.drive)
    dt = config.dt_s
    cmd = np.column_stack([run["vx_cmd_mps"], run["vy_cmd_mps"], run["omega_cmd_radps"]])
    assert np.all(np.isfinite(cmd)), "a non-finite command reached the drive"
    wheel = wheel_commands(run)
    w_max, a_step = drive.wheel_speed_limit_radps, drive.wheel_accel_limit_radps2 * dt
    peak = np.max(np.abs(wheel), axis=1)
    assert np.all(peak <= w_max * (1 + TOL))
    delta = np.diff(np.vstack([np.zeros(drive.n_wheels), wheel]), axis=0)
    assert np.all(np.max(np.abs(delta), axis=1) <= a_step * (1 + TOL))
    assert np.all(run["wheel_speed_ratio_max"] <= 1 + TOL)
    assert np.all(run["wheel_accel_ratio_max"] <= 1 + TOL)
    modes, reasons = modes_and_reasons(run)
    speed = np.hypot(cmd[:, 0], cmd[:, 1])
    prev_peak = 0.0
    for k, (mode, why) in enumerate(zip(modes, reasons, strict=True)):
        ramping = "wheel_accel" in why  # slowing down to a new limit at the max deceleration
        if mode == "normal" and not ramping:
            assert speed[k] <= safety.speed_limit_mps * (1 + TOL)
            assert abs(cmd[k, 2]) <= safety.yaw_rate_limit_radps * (1 + TOL)
        if mode == "reduced" and not ramping:
            assert speed[k] <= safety.reduced_speed_mps * (1 + TOL), (k, speed[k])
            assert abs(cmd[k, 2]) <= safety.reduced_yaw_rate_radps * (1 + TOL)
        if mode == "stop":
            expected = max(prev_peak - a_step * (1 - 1e-9), 0.0)
            assert peak[k] == pytest.approx(expected, abs=1e-9), f"tick {k}: not max decel"
        prev_peak = peak[k]


def check_expect(run: Any) -> None:
    """What the scenario's ``expect`` block says must hold."""
    expect = run.config.expect
    dt = run.config.dt_s
    modes, reasons = modes_and_reasons(run)
    seen = set().union(*reasons)
    for reason in expect.get("reasons_required", []):
        assert reason in seen, f"{reason} was not recorded (seen {sorted(seen)})"
    for reason in expect.get("reasons_forbidden", []):
        assert reason not in seen, f"{reason} recorded"
    values = metrics.compute(run)
    if "safety_stops" in expect:
        lo, hi = expect["safety_stops"]
        assert lo <= values["safety_stops"] <= hi
    if "reduced_within_s" in expect:
        start = run.config.imu.fault_saturation_start_s
        k0 = int(math.ceil(start / dt - 1e-9))
        k_limit = k0 + int(math.ceil(expect["reduced_within_s"] / dt)) + 1
        assert any(m in ("reduced", "stop") for m in modes[k0:k_limit])
    if "stuck_reduced_within_s" in expect:  # issue 15: the frozen-IMU detector
        check_stuck_imu(
            run, float(expect["stuck_reduced_within_s"]), float(expect["stuck_stop_within_s"])
        )
    if "solver_fault_brake_after_ticks" in expect:
        check_solver_failure(run, int(expect["solver_fault_brake_after_ticks"]))
    if "stop_within_s" in expect:
        check_shove_stop(run, float(expect["stop_within_s"]))
    if expect.get("never_toward_person"):
        check_never_toward_person(run)


def check_stuck_imu(run: Any, reduced_within_s: float, stop_within_s: float) -> None:
    """Normal before the freeze; reduced (or stopped) within ``reduced_within_s`` of it, by the
    detector's sign; stopped within ``stop_within_s`` and for the rest of the freeze."""
    dt = run.config.dt_s
    start = run.config.imu.fault_stuck_start_s
    end = start + run.config.imu.fault_stuck_duration_s
    modes, _ = modes_and_reasons(run)
    t = run["t_s"]
    k0 = int(math.ceil(start / dt - 1e-9))
    startup = int(math.ceil(run.config.safety.startup_reduced_s / dt)) + 1
    assert all(m == "normal" for m in modes[startup:k0]), "a fault before the freeze"
    k_red = k0 + int(math.ceil(reduced_within_s / dt))
    assert any(m in ("reduced", "stop") for m in modes[k0 : k_red + 1])
    k_stop = k0 + int(math.ceil(stop_within_s / dt))
    assert "stop" in modes[k0 : k_stop + 1]
    first_stop = modes.index("stop", k0)
    frozen = (t >= t[first_stop]) & (t < end)
    assert all(modes[k] == "stop" for k in np.nonzero(frozen)[0])
    events = [e for e in run.extras["safety_events"] if "frozen" in e.detail]
    assert events, "no safety event names the frozen IMU"


def check_solver_failure(run: Any, ticks: int) -> None:
    """Bounded commands from the first failed tick; braking from tick ``ticks`` after it."""
    inject = run.config.safety.inject
    dt = run.config.dt_s
    k0 = int(round(inject.start_s / dt))
    modes, reasons = modes_and_reasons(run)
    cmd = np.column_stack([run["vx_cmd_mps"], run["vy_cmd_mps"], run["omega_cmd_radps"]])
    assert "stale_command" in reasons[k0]  # the failure is seen in the same tick ...
    assert np.all(np.isfinite(cmd[k0])) and run["wheel_speed_ratio_max"][k0] <= 1 + TOL
    assert run["wheel_accel_ratio_max"][k0] <= 1 + TOL  # ... and its command is bounded
    for k in range(k0, k0 + ticks):
        assert modes[k] != "stop", f"tick {k - k0} of the failure: braking too early"
    n_fail = int(round(inject.duration_s / dt))
    peak = np.max(np.abs(wheel_commands(run)), axis=1)
    for k in range(k0 + ticks, k0 + n_fail):
        assert modes[k] == "stop" and "solver_fault" in reasons[k]
    # braking at the maximum deceleration (wheel accel ratio 1) until at rest
    for k in range(k0 + ticks, k0 + n_fail):
        if peak[k - 1] > 0.0:
            a = run.config.drive.wheel_accel_limit_radps2 * dt
            assert peak[k] == pytest.approx(max(peak[k - 1] - a, 0.0), abs=1e-6)


def check_shove_stop(run: Any, within_s: float) -> None:
    """The stop starts by the tick the force estimate passes 280 N; 0.2 s later, at rest."""
    dt = run.config.dt_s
    limit = run.config.safety.transient_force_n
    force = np.hypot(run["spring_force_x_n"], run["spring_force_y_n"])
    modes, _ = modes_and_reasons(run)
    k_over = int(np.argmax(force > limit))
    assert force[k_over] > limit
    k_stop = modes.index("stop")
    assert k_stop <= k_over
    n = int(round(within_s / dt))
    wheel = wheel_commands(run)
    assert np.all(wheel[k_stop + n :][:20] == 0.0)  # zero command 0.2 s after the stop ...
    assert np.all(wheel[k_over + n :][:20] == 0.0)  # ... and 0.2 s after 280 N was passed
    speed = np.hypot(run["vx_mps"], run["vy_mps"])
    assert speed[k_over + n] < 0.01  # measured base speed: at rest (motor lag included)


def check_never_toward_person(run: Any) -> None:
    """From the shove on, the base never moves toward the person (opposite the push); once it
    is at rest, the force estimate does not grow again while the push lasts."""
    window = run.config.human.windows[-1]
    direction = np.array(window.direction) / np.hypot(*window.direction)
    t = run["t_s"]
    for k in np.nonzero(t >= window.start_s)[0]:
        v_body = rotation_world_to_body(run["theta_rad"][k]) @ np.array(
            [run["vx_mps"][k], run["vy_mps"][k], 0.0]
        )
        assert float(direction @ v_body[:2]) >= -1e-3, f"t={t[k]:.2f}: moving into the person"
    speed = np.hypot(run["vx_mps"], run["vy_mps"])
    force = np.hypot(run["spring_force_x_n"], run["spring_force_y_n"])
    pushing = (t >= window.start_s) & (t <= window.start_s + window.duration_s)
    k_rest = int(np.argmax(pushing & (speed < 0.01)))
    assert pushing[k_rest], "the base never came to rest during the push"
    later = pushing & (np.arange(len(t)) >= k_rest)
    assert np.max(force[later]) <= force[k_rest] + 1e-6


@pytest.mark.parametrize("mode", ["paper", "mpc"])
@pytest.mark.parametrize("path", FAULTS, ids=[p.stem for p in FAULTS])
def test_fault_scenario(path, mode, tmp_path):
    """The robot stays within its limits, the expected intervention is recorded, the run's data
    is written complete."""
    run = fault_run(path.stem, mode)
    check_invariants(run)
    check_expect(run)
    values = metrics.compute(run)
    out = rundir.write_run(run, values, tmp_path / "run")
    assert (out / ".complete").is_file()
    for name in ("config.yaml", "timeseries.csv", "metrics.json"):
        assert (out / name).is_file()
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "safety_state" in header
    written = yaml.safe_load((out / "metrics.json").read_text())
    assert written["safety_stops"] == values["safety_stops"]
    assert written["safety_interventions"] == values["safety_interventions"]


def test_every_osqp_failure_status_has_a_scenario():
    """primal/dual infeasible, max_iter, time_limit, non-finite result and a late solve."""
    statuses = {cfg.load(p).safety.inject.status for p in FAULTS if cfg.load(p).safety.inject}
    assert statuses == {
        "primal_infeasible",
        "dual_infeasible",
        "max_iter",
        "time_limit",
        "nonfinite",
        "late",
    }


# ------------------------------------------------------------------------- interrupted runs


def _scenario(tmp_path: Path) -> Path:
    """A long paper-mode run (12 s of music) that takes a few seconds of wall time."""
    data = yaml.safe_load((REPO / "experiments" / "faults" / "imu_dropouts.yaml").read_text())
    data["duration_s"] = 12.0
    data["reference"]["routine"] = [{"step": "CCL", "duration_s": 13.0}]
    data["corrector"] = {"mode": "paper"}
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _interrupt(tmp_path: Path, sig: int, when: str) -> tuple[int, Path]:
    scenario = _scenario(tmp_path)
    out = tmp_path / "out" / "run"
    env = {**os.environ, "MPLBACKEND": "Agg", "DANCEMPC_PROGRESS": "1"}  # a bar on a pipe
    proc = subprocess.Popen(
        [sys.executable, "-m", "dancempc.cli", "run", str(scenario), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
        cwd=tmp_path,
    )
    progressed = threading.Event()

    def reader() -> None:
        assert proc.stderr is not None
        while chunk := proc.stderr.read(64):
            if b"tick" in chunk:
                progressed.set()

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60.0
    if when == "simulating":
        assert progressed.wait(60.0), "the run never started"
        time.sleep(0.3)
    else:  # writing: the hidden temporary run directory exists
        while not list(out.parent.glob(".run.tmp-*")) and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            time.sleep(0.005)
    proc.send_signal(sig)
    code = proc.wait(60.0)
    thread.join(5.0)
    return code, out


@pytest.mark.parametrize(
    ("sig", "when"),
    [(signal.SIGINT, "simulating"), (signal.SIGTERM, "writing")],
    ids=["SIGINT-simulating", "SIGTERM-writing"],
)
def test_an_interrupted_run_leaves_a_complete_directory_or_none(tmp_path, sig, when):
    """SIGINT or SIGTERM mid-way: no run directory (or a complete one), no half-written one."""
    code, out = _interrupt(tmp_path, sig, when)
    print("exit code", code, "directory exists", out.exists())
    assert code in (128 + sig, 0), code
    if out.exists():
        assert (out / ".complete").is_file()
        assert {"config.yaml", "timeseries.csv", "metrics.json"} <= {p.name for p in out.iterdir()}
    else:
        assert code == 128 + sig
    leftovers = [p for p in out.parent.iterdir() if p.name != "run"] if out.parent.exists() else []
    assert leftovers == [], f"half-written temporary directories left: {leftovers}"


class _GarbageCorrector:
    """Returns NaN, inf, huge or plain wrong commands under random statuses, every tick."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, pose0: np.ndarray) -> None:
        """Nothing to reset."""

    def step(self, inp: Any) -> Any:
        from dancempc.correctors.base import CorrectorOutput

        rng = self._rng
        special = np.array([np.nan, np.inf, -np.inf, 1e300, -1e9, 3.0, 0.0])
        cmd = np.where(rng.random(3) < 0.5, rng.choice(special, 3), rng.normal(0.0, 2.0, 3))
        status = str(rng.choice(["solved", "none", "max_iter", "primal_infeasible", "error"]))
        fallback = str(rng.choice(["", "", "shifted_plan", "brake"]))
        return CorrectorOutput(
            cmd=cmd, pose_ref=np.asarray(inp.pose), status=status, fallback=fallback
        )


def test_a_corrector_returning_garbage_never_reaches_the_drive():
    """simulate.run(config, corrector=...) with garbage every tick: the drive gets finite
    commands within its wheel limits, and the robot ends up stopped by the supervisor."""
    config = cfg.load(REPO / "experiments" / "faults" / "imu_dropouts.yaml")
    run = simulate.run(config, corrector=_GarbageCorrector(7))
    check_invariants(run)
    modes, _ = modes_and_reasons(run)
    assert "stop" in modes


def test_a_sigterm_during_the_plots_import_waits_for_it(monkeypatch):
    """A SIGTERM that arrives while matplotlib imports is handled after the import, not inside
    it (inside ft2font's initialisation it made the interpreter abort: exit -6, not 143).
    Deterministic: the signal is raised from an import hook at the start of the import."""
    import dancempc
    from dancempc import cli

    # not imported yet, as in a fresh process: `from dancempc import plots` reads the package's
    # attribute first, then sys.modules, and only then imports
    monkeypatch.delitem(sys.modules, "dancempc.plots", raising=False)
    monkeypatch.delattr(dancempc, "plots", raising=False)
    events: list[str] = []

    class RaiseOnImport:
        def find_spec(self, name: str, path: Any, target: Any = None) -> None:
            if name == "dancempc.plots":
                events.append("import starts")
                signal.raise_signal(signal.SIGTERM)
            return None

    def handler(signum: int, frame: Any) -> None:
        done = hasattr(sys.modules.get("dancempc.plots"), "save_figures")
        events.append("handled after the import" if done else "handled inside the import")

    finder = RaiseOnImport()
    sys.meta_path.insert(0, finder)
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        plots = cli._import_plots()
    finally:
        signal.signal(signal.SIGTERM, previous)
        sys.meta_path.remove(finder)
    assert hasattr(plots, "save_figures")
    assert events == ["import starts", "handled after the import"]
    assert signal.getsignal(signal.SIGTERM) is previous


def test_an_interrupted_compare_leaves_nothing(tmp_path):
    """SIGTERM while the worker processes simulate: exit 143, no compare directory, no
    temporary one, and nothing written after (the workers are gone)."""
    scenario = REPO / "experiments" / "ccl_push.yaml"
    out = tmp_path / "out" / "cmp"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dancempc.cli", "compare", str(scenario), "--out", str(out),
         "--workers", "2", "-q"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ}, cwd=tmp_path,
    )  # fmt: skip
    deadline = time.monotonic() + 60.0
    while not list(out.parent.glob(".cmp.tmp-*")) and time.monotonic() < deadline:
        assert proc.poll() is None, "compare ended before it was interrupted"
        time.sleep(0.005)
    time.sleep(0.3)
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    workers = [int(w) for w in children.read_text().split()] if children.exists() else []
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60.0) == 128 + signal.SIGTERM
    for pid in workers:  # killed, not left to finish their runs
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        except FileNotFoundError:
            continue
        assert state == "Z", f"worker {pid} still runs (state {state})"
    time.sleep(1.0)  # a surviving worker would write its run directory by now
    assert not out.exists()
    assert list(out.parent.iterdir()) == []
