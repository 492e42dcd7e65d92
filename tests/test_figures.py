"""Figures, run outcomes and `dancempc plot` (issue 17 items 2 and 5)."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure

from dancempc import config as cfg
from dancempc import plots, rundir, simulate
from dancempc.cli import main
from dancempc.outcome import judge
from tests.conftest import REPO

FAULT = REPO / "experiments" / "faults" / "solver_dual_infeasible.yaml"


def _stopped_config(tmp_path: Path, mode: str = "paper") -> Path:
    """A forced corrector fault from 1.5 s to the end: the supervisor stops for good."""
    data = yaml.safe_load(FAULT.read_text())
    data["safety"]["inject"]["duration_s"] = 2.0
    data["corrector"]["mode"] = mode
    path = tmp_path / "stopped.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@cache
def _stopped_run() -> simulate.Run:
    data = yaml.safe_load(FAULT.read_text())
    data["safety"]["inject"]["duration_s"] = 2.0
    data["corrector"]["mode"] = "paper"
    return simulate.run(cfg.load_dict(data, base_dir=str(FAULT.parent)))


def test_importing_plots_keeps_the_backend() -> None:
    """A notebook's backend survives `import dancempc.plots` (no matplotlib.use on import)."""
    code = (
        "import matplotlib; matplotlib.use('svg'); import dancempc.plots, dancempc.cli; "
        "print(matplotlib.get_backend())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "svg"


def test_figures_are_returned_not_saved(tmp_path: Path) -> None:
    run = _stopped_run()
    figures = plots.run_figures(run)
    assert set(figures) == {
        "fig2_attitude.png", "fig3_relative.png", "fig4_trajectory.png", "fig5_timeline.png",
    }  # fmt: skip
    assert all(isinstance(f, Figure) for f in figures.values())
    assert list(tmp_path.iterdir()) == []
    paths = plots.save_figures(figures, tmp_path)
    assert sorted(p.name for p in paths) == sorted(figures)
    assert all(p.stat().st_size > 1000 for p in paths)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(figures)  # no temporary left


def _span_colours(fig: Figure) -> set[tuple[float, ...]]:
    colours = set()
    for ax in fig.axes:
        for patch in ax.patches:
            colours.add(tuple(np.round(patch.get_facecolor()[:3], 3)))
    return colours


def test_a_stopped_run_says_so_everywhere() -> None:
    """Outcome 'stopped'; the timeline shades the stop span; every title names it."""
    run = _stopped_run()
    outcome = judge(run.data, run.config.dt_s)
    assert outcome.status == "stopped"
    assert outcome.stop_reasons == ("solver_fault",)
    assert 1.5 <= outcome.stop_time_s < 1.7
    figures = plots.run_figures(run)
    stop_rgb = tuple(np.round(to_rgba(plots.SAFETY_COLOURS["stop"])[:3], 3))
    assert stop_rgb in _span_colours(figures["fig5_timeline.png"])
    for name, fig in figures.items():
        titles = " ".join(ax.get_title() for ax in fig.axes)
        assert "STOPPED" in titles, name
    # the budget line is drawn at the configured budget [ms]
    timeline = figures["fig5_timeline.png"]
    budget_ms = 1e3 * run.config.solver.time_budget_s
    ys = [line.get_ydata()[0] for line in timeline.axes[2].lines if "budget" in line.get_label()]
    assert ys == [pytest.approx(budget_ms)]


def test_a_clean_run_is_ok() -> None:
    data = yaml.safe_load((REPO / "experiments" / "ccl_push.yaml").read_text())
    data.update(duration_s=2.0, plant={"kind": "linear"})
    run = simulate.run(cfg.load_dict(data))
    outcome = judge(run.data, run.config.dt_s)
    assert outcome.status == "ok", outcome.summary
    titles = " ".join(ax.get_title() for f in plots.run_figures(run).values() for ax in f.axes)
    assert "STOPPED" not in titles and "degraded" not in titles


_STATES = st.sampled_from(
    ["normal", "reduced:startup", "stop:force_transient", "reduced:estimator_fault", "normal"]
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(_STATES, st.booleans()), min_size=1, max_size=60))
def test_outcome_properties(ticks: list[tuple[str, bool]]) -> None:
    """Stopped iff the last tick is a stop; spans cover exactly the flagged ticks; ok iff clean."""
    dt = 0.02
    states = np.array([s for s, _ in ticks], dtype=object)
    fallback = np.array(["hold" if f else "" for _, f in ticks], dtype=object)
    data = {"t_s": dt * np.arange(len(ticks)), "safety_state": states, "fallback": fallback}
    outcome = judge(data, dt)
    is_stop = np.array([s.startswith("stop") for s in states])
    assert (outcome.status == "stopped") == bool(is_stop[-1])
    assert sum(b - a for a, b in outcome.spans["stop"]) == pytest.approx(is_stop.sum() * dt)
    assert outcome.fallback_ticks == sum(f for _, f in ticks)
    degraded = any("estimator_fault" in s for s in states)
    assert outcome.ok == (not is_stop.any() and not degraded and not outcome.fallback_ticks)
    assert ("STOPPED" in outcome.summary) == (outcome.status == "stopped")


def test_run_table_and_summary_report_a_stop(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["run", str(_stopped_config(tmp_path)), "--out", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    table_row = next(line for line in printed.splitlines() if line.startswith("outcome"))
    assert "STOPPED" in table_row
    assert "note: paper: STOPPED at 1." in printed
    saved = json.loads((out / "metrics.json").read_text())["outcome"]
    assert saved["status"] == "stopped" and saved["stop_reasons"] == ["solver_fault"]


def test_plot_regenerates_run_and_compare_figures(tmp_path: Path, capsys) -> None:
    """`dancempc plot` redraws a run directory's and a compare directory's figures."""
    exp = _stopped_config(tmp_path)
    assert (
        main(["compare", str(exp), "--out", str(tmp_path / "cmp"), "--figures", "all", "-q"]) == 0
    )
    cmp = tmp_path / "cmp"
    removed = [cmp / "paper" / "fig5_timeline.png", cmp / "comparison" / "top_view.png"]
    for path in removed:
        path.unlink()
    capsys.readouterr()
    assert main(["plot", str(cmp)]) == 0
    printed = capsys.readouterr().out
    assert all(p.is_file() for p in removed)
    assert "STOPPED" in printed and "mpc" in printed
    (cmp / "mpc" / "fig2_attitude.png").unlink()
    assert main(["plot", str(cmp / "mpc")]) == 0
    assert (cmp / "mpc" / "fig2_attitude.png").is_file()
    # the rebuilt run draws what the simulated one drew (same data up to the CSV's 9 digits)
    rebuilt = rundir.read_run(cmp / "paper")
    original = _stopped_run()
    np.testing.assert_allclose(rebuilt["x_m"], original["x_m"], rtol=1e-8, atol=1e-9)
    assert judge(rebuilt.data, rebuilt.config.dt_s) == judge(original.data, original.config.dt_s)


@pytest.mark.parametrize(
    ("choice", "comparison", "per_run"),
    [("comparison", True, False), ("all", True, True), ("none", False, False)],
)
def test_compare_draws_each_figure_once(
    tmp_path: Path, choice: str, comparison: bool, per_run: bool
) -> None:
    """`compare --figures`: the overlays only (default), also every run's Fig. 2-5, or none."""
    out = tmp_path / "cmp"
    args = ["compare", str(_stopped_config(tmp_path)), "--out", str(out), "-q"]
    assert main(args if choice == "comparison" else [*args, "--figures", choice]) == 0
    pngs = {p.relative_to(out).as_posix() for p in out.rglob("*.png")}
    overlays = {f"comparison/{n}" for n in plots.COMPARISON_FIGURES}
    runs = {f"{m}/{n}" for m in ("paper", "paper_feedback", "mpc") for n in plots.RUN_FIGURES}
    assert pngs == (overlays if comparison else set()) | (runs if per_run else set())
    assert all(rundir.is_run_dir(out / m) for m in ("paper", "paper_feedback", "mpc"))


def test_figures_have_no_layout_engine() -> None:
    """Fixed margins: savefig draws each figure once (a layout engine draws it twice)."""
    run = _stopped_run()
    figures = {**plots.run_figures(run), **plots.comparison_figures({"paper": run})}
    assert set(figures) == set(plots.RUN_FIGURES) | set(plots.COMPARISON_FIGURES)
    for name, fig in figures.items():
        assert fig.get_layout_engine() is None, name


def test_titles_and_legends_stay_inside_the_figure() -> None:
    """The fixed margins fit the (wrapped) multi-line titles of a stopped run, the axis labels
    and the legends: every text's drawn box lies within the figure (1 px tolerance)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    run = _stopped_run()
    figures = {**plots.run_figures(run), **plots.comparison_figures({"paper": run, "mpc": run})}
    for name, fig in figures.items():
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        renderer = canvas.get_renderer()
        width, height = canvas.get_width_height()
        # each axes' tight box holds its drawn tick labels, axis labels, title and legend
        boxes = [ax.get_tightbbox(renderer) for ax in fig.axes]
        boxes += [leg.get_window_extent(renderer) for leg in fig.legends]
        for box in boxes:
            assert box.x0 >= -1 and box.y0 >= -1, name
            assert box.x1 <= width + 1 and box.y1 <= height + 1, name
        # the title does not overlap the axes below it
        top_axes = max(fig.axes, key=lambda ax: ax.get_position().y1)
        title_box = top_axes.title.get_window_extent(renderer)
        assert title_box.y0 >= top_axes.get_window_extent(renderer).y1 - 1, name


def test_plot_rejects_other_folders(tmp_path: Path, capsys) -> None:
    assert main(["plot", str(tmp_path)]) == 2
    assert "neither a run directory" in capsys.readouterr().err


def test_comparison_figures_draw_the_named_ones() -> None:
    """Each comparison figure can be drawn alone (compare draws them in parallel processes)."""
    run = _stopped_run()
    for name in plots.COMPARISON_FIGURES:
        assert list(plots.comparison_figures({"paper": run}, [name])) == [name]
    with pytest.raises(ValueError, match="no comparison figure"):
        plots.comparison_figures({"paper": run}, ["fig2_attitude.png"])


def test_warming_up_loads_the_first_figures_costs_and_changes_no_pixel(tmp_path: Path) -> None:
    """plots.warm_up (compare calls it before forking its figure workers) builds mathtext's
    parser (the symlog tick labels) and finds the fonts; the comparison figures drawn after it
    in a fresh process are pixel for pixel those of a process that did not warm up."""
    import pickle

    runs = tmp_path / "runs.pkl"
    runs.write_bytes(pickle.dumps({"paper": _stopped_run(), "mpc": _stopped_run()}))
    code = (
        "import hashlib, pickle, sys\n"
        "from matplotlib.backends.backend_agg import FigureCanvasAgg\n"
        "from matplotlib import font_manager\n"
        "from matplotlib.mathtext import MathTextParser\n"
        "from dancempc import plots\n"
        "runs = pickle.loads(open(sys.argv[1], 'rb').read())\n"
        "if sys.argv[2] == 'warm':\n"
        "    plots.warm_up()\n"
        "    fonts = font_manager.fontManager._findfont_cached.cache_info().currsize\n"
        "    print(MathTextParser._parser is not None, fonts > 0)\n"
        "for name, fig in plots.comparison_figures(runs).items():\n"
        "    canvas = FigureCanvasAgg(fig)\n"
        "    canvas.draw()\n"
        "    print(name, hashlib.sha256(bytes(canvas.buffer_rgba())).hexdigest())\n"
    )
    out = {
        how: subprocess.run(
            [sys.executable, "-c", code, str(runs), how], capture_output=True, text=True,
            check=True, timeout=300,
        ).stdout.splitlines()
        for how in ("cold", "warm")
    }  # fmt: skip
    assert out["warm"][0] == "True True"
    assert out["warm"][1:] == out["cold"] and len(out["cold"]) == len(plots.COMPARISON_FIGURES)


@pytest.mark.parametrize("text", ["{", "[1, 2]", ""])
def test_plot_of_a_run_with_a_malformed_metrics_json_fails_naming_it(
    tmp_path: Path, capsys, text: str
) -> None:
    """A broken metrics.json: exit 2 naming the file, before any figure is redrawn (it was a
    JSONDecodeError traceback, exit 1, after the figures)."""
    out = tmp_path / "run"
    assert main(["run", str(_stopped_config(tmp_path)), "--out", str(out), "-q"]) == 0
    (out / "metrics.json").write_text(text)
    (out / "fig2_attitude.png").unlink()
    capsys.readouterr()
    assert main(["plot", str(out)]) == 2
    err = capsys.readouterr().err
    assert "metrics.json" in err and "malformed" in err
    assert not (out / "fig2_attitude.png").exists()
