"""Paper vs MPC on the same scenario (issue 5): the scenario library and `dancempc compare`."""

import json

import numpy as np
import pytest

from dancempc import metrics
from dancempc.cli import main
from dancempc.modes import MODES
from dancempc.robot import imu as imu_module
from tests.conftest import EXPERIMENTS, cached_run, experiment


def _both(name, *items):
    return {mode: cached_run(name, (("corrector.mode", mode), *items)) for mode in ("paper", "mpc")}


def test_modes_see_identical_noise_and_human(monkeypatch):
    """Both modes draw bit-identical IMU noise and get the identical scripted human force."""
    states: dict[str, list] = {"paper": [], "mpc": []}
    current = {"mode": "paper"}
    original = imu_module.ImuModel.measure

    def spy(self, *args, **kwargs):
        states[current["mode"]].append(self._rng.bit_generator.state["state"]["state"])
        return original(self, *args, **kwargs)

    monkeypatch.setattr(imu_module.ImuModel, "measure", spy)
    from dancempc import simulate

    runs = {}
    for mode in ("paper", "mpc"):
        current["mode"] = mode
        runs[mode] = simulate.run(experiment("ccl_push", **{"corrector.mode": mode}))
    assert len(states["paper"]) == len(states["mpc"]) > 1000
    assert states["paper"] == states["mpc"]
    for column in ("human_force_x_n", "human_force_y_n", "human_torque_z_nm"):
        np.testing.assert_array_equal(runs["paper"][column], runs["mpc"][column])
    # The modes really differ in what the robot did.
    assert not np.array_equal(runs["paper"]["vx_cmd_mps"], runs["mpc"]["vx_cmd_mps"])


@pytest.mark.parametrize("name", ["ccl_push", "leading_partner"])
def test_mpc_force_not_worse_and_within_limits(name):
    """MPC's RMS interaction force is lower than paper's or within 5%; no limit violations."""
    runs = _both(name)
    m = {mode: metrics.compute(r) for mode, r in runs.items()}
    assert m["mpc"]["force_rms_n"] <= 1.05 * m["paper"]["force_rms_n"]
    assert m["mpc"]["limit_violation_ticks"] == 0
    assert m["mpc"]["demand_violation_ticks"] == 0  # the MPC itself never asks for too much


def test_impulse_tap_ignored():
    """A 0.1 s tap at rest moves the robot less than 5 mm in either mode."""
    limit = experiment("impulse_tap").expect["max_displacement_m"]
    for mode, run in _both("impulse_tap").items():
        disp = np.hypot(run["x_m"] - run["x_m"][0], run["y_m"] - run["y_m"][0])
        assert np.max(disp) < limit, mode
        assert np.all(run["active_x"] == 0.0), mode


def test_twist_transient_does_not_rotate():
    """A short twist during a step keeps the heading within 2 degrees of the desired."""
    for mode, run in _both("twist_transient").items():
        err = np.abs(run["theta_rad"] - run["theta_des_rad"])
        assert np.max(err) < np.deg2rad(2.0), mode
        assert np.all(run["active_z"] == 0.0), mode


@pytest.mark.slow
def test_long_routine_finishes_on_the_beat():
    """30 s of waltz: both modes run to the end; MPC has no fallback and ends within 0.1 s."""
    expect = experiment("long_routine").expect
    runs = _both("long_routine")
    for mode, run in runs.items():
        assert run["t_s"][-1] == pytest.approx(30.0 - 0.02), mode
    m = metrics.compute(runs["mpc"])
    assert m["fallbacks"] == expect["mpc_fallbacks"]
    assert m["beat_lag_s"] <= expect["mpc_beat_lag_s"]
    assert m["limit_violation_ticks"] == 0


def test_compare_cli(tmp_path, capsys):
    """`dancempc compare` writes both run directories, comparison.json, the table and figures."""
    import yaml

    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data["duration_s"] = 2.0
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "cmp"
    assert main(["compare", str(path), "--out", str(out), "--seed", "7"]) == 0
    comparison = json.loads((out / "comparison" / "comparison.json").read_text())
    assert set(comparison) == set(MODES)
    for mode in MODES:
        assert (out / mode / "timeseries.csv").is_file()
        assert comparison[mode]["force_rms_n"] == pytest.approx(
            json.loads((out / mode / "metrics.json").read_text())["force_rms_n"]
        )
        for key in metrics_keys():
            assert key in comparison[mode]
    for fig in ("top_view.png", "velocity_wheels.png", "force_pitch_solve.png"):
        assert (out / "comparison" / fig).stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "force_rms_n" in printed and "paper" in printed and "mpc" in printed


def metrics_keys():
    return [
        "force_rms_n", "force_peak_n", "impulse_ns", "effort_j", "track_rms_m", "track_final_m",
        "compliance_m_per_ns", "wheel_speed_ratio_max", "accel_ratio_max",
        "limit_violation_ticks", "jerk_rms_mps3", "beat_lag_s", "solve_time_median_s",
        "solve_time_p99_s", "fallbacks",
    ]  # fmt: skip


def _short_compare_config(tmp_path, name="ccl_push", **updates):
    """An experiment for 2 s on the linear plant, with a solve budget no load can miss (so the
    late-solve fallback, which reads the wall clock, never fires and the runs are exact)."""
    import yaml

    data = yaml.safe_load((EXPERIMENTS / f"{name}.yaml").read_text())
    data.update({"duration_s": 2.0, "plant": {"kind": "linear"}, "solver": {"time_budget_s": 1.0}})
    data.update(updates)
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("name", ["ccl_push", "leading_partner"])
def test_compare_in_worker_processes_gives_the_serial_results(tmp_path, name):
    """--workers 2 (forked processes) writes what --workers 1 (this process) writes: the same
    time series bit for bit and the same metrics, the machine-dependent solve times aside; the
    runs sent back by the workers draw the overlays (a leading partner's path too)."""
    from dancempc.campaign import TIMING_METRICS
    from dancempc.rundir import read_timeseries

    path = _short_compare_config(tmp_path, name)
    outs = {k: tmp_path / f"cmp{k}" for k in (1, 2)}
    for k, out in outs.items():
        assert main(["compare", str(path), "--out", str(out), "--workers", str(k), "-q"]) == 0
    cmp = {
        k: json.loads((o / "comparison" / "comparison.json").read_text()) for k, o in outs.items()
    }
    for mode in MODES:
        a, b = (
            read_timeseries(outs[1] / mode / "timeseries.csv"),
            read_timeseries(outs[2] / mode / "timeseries.csv"),
        )
        assert list(a) == list(b)
        for column in a:
            if column != "solve_time_s":
                np.testing.assert_array_equal(a[column], b[column], err_msg=f"{mode} {column}")
        for key in set(cmp[1][mode]) - set(TIMING_METRICS) - {"provenance"}:
            assert cmp[1][mode][key] == cmp[2][mode][key], (mode, key)
    for out in outs.values():
        assert len(list((out / "comparison").glob("*.png"))) == 3


def test_compare_reports_a_worker_error_with_exit_2(tmp_path, capsys):
    """A run that fails in a worker process (the plant diverges): exit 2, its message, no
    traceback and no output directory."""
    path = _short_compare_config(
        tmp_path,
        human={"kind": "scripted", "windows": [
            {"start_s": 0.5, "duration_s": 1.0, "ramp_s": 0.1, "magnitude_n": 10_000.0,
             "direction": [1.0, 0.0]},
        ]},
    )  # fmt: skip
    out = tmp_path / "cmp"
    assert main(["compare", str(path), "--out", str(out), "--workers", "2", "-q"]) == 2
    err = capsys.readouterr().err
    assert "the plant diverged at t = " in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    "experiment_name", ["ccl_push", "leading_partner", "faults/gyro_bias_step"]
)
def test_preload_leaves_the_workers_nothing_to_import(experiment_name, tmp_path):
    """compare imports before it forks what each mode's run loads (simulate.preload): after
    it, simulating and writing every mode imports no further module of dancempc or of the
    heavy libraries (a fresh interpreter, so that nothing was imported before)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from dancempc import config as cfg, metrics, rundir, simulate\n"
        f"base = cfg.load({str(EXPERIMENTS / (experiment_name + '.yaml'))!r})\n"
        "modes = ('paper', 'paper_feedback', 'mpc')\n"
        "runs = [base.with_updates({'corrector.mode': m}) for m in modes]\n"
        "simulate.preload(runs)\n"
        "before = set(sys.modules)\n"
        "for i, e in enumerate(runs):\n"
        "    r = simulate.run(e)\n"
        f"    rundir.write_run(r, metrics.compute(r), {str(tmp_path)!r} + f'/run{{i}}')\n"
        "heavy = ('dancempc', 'casadi', 'pinocchio', 'osqp', 'daqp', 'mcap', 'scipy', 'filterpy')\n"
        "print(sorted(m for m in set(sys.modules) - before if m.split('.')[0] in heavy))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=600
    )
    assert out.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize(("cores", "expected"), [(1, 1), (2, 3), (8, 3)])
def test_compare_runs_each_mode_in_its_own_process_by_default(tmp_path, monkeypatch, cores,
                                                               expected):  # fmt: skip
    """Without --workers the three modes run on three processes when there is more than one
    core (unequal runs: none waits for a worker to free up while a core idles), in this process
    on one core; the comparison's figures (their costs known, no waiting) on at most one process
    a core: the figure process's lanes with worker processes, else in this process."""
    from dancempc import campaign, figure_process

    seen = []
    real = campaign.map_local
    real_draw = figure_process.FigureProcess.draw

    def recording(fn, calls, workers, *args, **kwargs):
        seen.append((fn.__name__, len(calls), workers))
        return real(fn, calls, workers, *args, **kwargs)

    def drawing(self, runs, groups, out_dir):
        seen.append(("FigureProcess.draw", sum(len(g) for g in groups), len(groups)))
        return real_draw(self, runs, groups, out_dir)

    monkeypatch.setattr(campaign, "map_local", recording)
    monkeypatch.setattr(figure_process.FigureProcess, "draw", drawing)
    monkeypatch.setattr("os.cpu_count", lambda: cores)
    out = tmp_path / "cmp"
    assert main(["compare", str(_short_compare_config(tmp_path)), "--out", str(out), "-q"]) == 0
    assert seen[0] == ("_compare_mode", 3, expected)
    drawn_by = "_save_comparison_figure" if expected == 1 else "FigureProcess.draw"
    assert seen[1] == (drawn_by, 3, min(expected, cores))


def test_compare_runs_with_one_blas_thread_and_gives_it_back(tmp_path, monkeypatch):
    """compare's processes use one BLAS thread (OpenBLAS's idle threads spin after each small
    product, on the cores the runs share) while it forks its workers; the caller's limits are
    back after it."""
    from threadpoolctl import threadpool_info

    from dancempc import campaign, plots

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    seen = []
    real = campaign.map_local

    def recording(fn, calls, workers, *args, **kwargs):
        seen.append(blas_threads())
        return real(fn, calls, workers, *args, **kwargs)

    monkeypatch.setattr(campaign, "map_local", recording)
    figure_process = tmp_path / "figure_process_blas.json"

    def warm_up():  # in the figure process (forked): record its BLAS threads
        figure_process.write_text(json.dumps(blas_threads()))

    monkeypatch.setattr(plots, "warm_up", warm_up)
    before = blas_threads()
    out = tmp_path / "cmp"
    for workers in ("1", "2"):  # figures drawn in this process / in the figure process
        args = ["compare", str(_short_compare_config(tmp_path)), "--out", str(out / workers)]
        assert main([*args, "--workers", workers, "-q"]) == 0
    seen.append(json.loads(figure_process.read_text()))
    assert len(seen) == 4 and all(threads and set(threads) == {1} for threads in seen)
    assert blas_threads() == before
