"""The figure process of `dancempc compare` (issue 13): it imports matplotlib while the caller
imports the simulation, draws the very figures the caller would draw, and leaves nothing behind."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import time
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dancempc import plots
from dancempc.cli import main
from dancempc.errors import DanceMpcError
from dancempc.figure_process import (
    COMPARISON_FIGURE_AXES,
    COMPARISON_FIGURES,
    FigureProcess,
    FigureRun,
    assign_lanes,
    figure_runs,
)
from tests.conftest import REPO, cached_run, experiment

HEAVY = ("dancempc.config", "dancempc.simulate", "dancempc.safety", "pydantic", "scipy")
"""What the figure process must not need: the simulation's modules (the caller imports them
on its own core meanwhile)."""


def _runs() -> dict[str, object]:
    return {
        "paper": cached_run("ccl_push", (("corrector.mode", "paper"),)),
        "mpc": cached_run("ccl_push", (("corrector.mode", "mpc"),)),
    }


@cache
def _stopped_leading_runs() -> dict[str, object]:
    """A leading partner (the top view draws its path) and a stopped run (titles grow)."""
    from dancempc import simulate

    short = {"duration_s": 3.0, "plant.kind": "linear"}
    stop = {"safety.inject": {"status": "dual_infeasible", "start_s": 1.0, "duration_s": 2.0}}
    return {
        "paper": simulate.run(experiment("leading_partner", **short, **stop)),
        "mpc": simulate.run(experiment("leading_partner", **{"corrector.mode": "mpc"}, **short)),
    }


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def _pngs(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.glob("*.png"))}


def test_plots_and_figure_data_need_no_simulation_modules(tmp_path: Path) -> None:
    """A fresh interpreter imports dancempc.plots, unpickles the figure data of real runs (a
    leading partner, a stopped run), draws and saves their comparison figures without importing
    configs, pydantic or SciPy (which would cost the figure process a fifth of a second)."""
    data = tmp_path / "runs.pkl"
    data.write_bytes(pickle.dumps(figure_runs(_stopped_leading_runs())))
    code = (
        "import pickle, sys\n"
        "from dancempc import plots\n"
        "runs = pickle.loads(open(sys.argv[1], 'rb').read())\n"
        "assert all(isinstance(r, plots.FigureRun) for r in runs.values())\n"
        "plots.warm_up()\n"
        "saved = plots.save_figures(plots.comparison_figures(runs), sys.argv[2])\n"
        "assert len(saved) == len(plots.COMPARISON_FIGURES)\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(data), str(tmp_path)], capture_output=True, text=True,
        check=True, cwd=REPO, timeout=300,
    )  # fmt: skip
    assert out.stdout.strip() == "[]"
    assert len(list(tmp_path.glob("*.png"))) == len(COMPARISON_FIGURES)


@pytest.mark.parametrize("lanes", [1, 2, 3])
def test_the_figure_process_draws_the_callers_figures(tmp_path: Path, lanes: int) -> None:
    """Byte for byte the PNGs this process draws from the same runs, however many lanes."""
    runs = _stopped_leading_runs()
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    there.mkdir()
    plots.save_figures(plots.comparison_figures(runs), here)
    groups = assign_lanes(COMPARISON_FIGURE_AXES, lanes)
    with FigureProcess(lanes) as drawer:
        saved = drawer.draw(figure_runs(runs), groups, there)
    assert saved == {name: there / name for name in COMPARISON_FIGURES}
    assert _pngs(there) == _pngs(here) and len(_pngs(here)) == len(COMPARISON_FIGURES)
    top = plots.comparison_figures(runs)["top_view.png"].axes[0]
    assert "partner's path" in [line.get_label() for line in top.lines]


def test_figure_data_draw_what_the_runs_draw() -> None:
    """comparison_figures of FigureRun records is that of the runs (the same artists' data)."""
    runs = _stopped_leading_runs()
    direct = plots.comparison_figures(runs)
    via = plots.comparison_figures(figure_runs(runs))
    for name in COMPARISON_FIGURES:
        lines_a = [ln.get_xydata().tolist() for ax in direct[name].axes for ln in ax.lines]
        lines_b = [ln.get_xydata().tolist() for ax in via[name].axes for ln in ax.lines]
        assert lines_a == lines_b, name
        titles = [[ax.get_title() for ax in f.axes] for f in (direct[name], via[name])]
        assert titles[0] == titles[1], name
    paper = figure_runs(runs)["paper"]
    assert isinstance(paper, FigureRun) and paper.outcome.status == "stopped"
    assert paper.partner_path_m is not None and figure_runs(runs)["mpc"].partner_path_m is None


def test_a_drawing_error_is_raised_in_the_caller(tmp_path: Path) -> None:
    with FigureProcess(2) as drawer, pytest.raises(ValueError, match="no comparison figure"):
        drawer.draw(figure_runs(_runs()), [["top_view.png"], ["nonsense.png"]], tmp_path)


def test_closing_before_drawing_leaves_no_process_and_no_file(tmp_path: Path) -> None:
    """Closed while it imports or waits (an interrupted compare): every lane is gone at once and
    nothing is ever written."""
    for wait_s in (0.0, 5.0):
        drawer = FigureProcess(2)
        first = drawer._pids[0]
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not drawer._conns[0].poll(0.05):
            pass  # with wait_s: until it has imported matplotlib and forked its other lane
        drawer.close()
        lanes = drawer._lane_pids or [first]
        # killed: gone within moments (a lane's pipe closes as it exits, just before the kernel
        # marks it a zombie; close() waits for the pipe)
        deadline = time.monotonic() + 10.0
        while any(_alive(pid) for pid in lanes) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not any(_alive(pid) for pid in lanes), (wait_s, lanes)
        assert not os.listdir(tmp_path)
    assert drawer._lane_pids is not None and len(drawer._lane_pids) == 2


def test_a_figure_process_draws_once(tmp_path: Path) -> None:
    with FigureProcess(1) as drawer:
        drawer.draw(figure_runs(_runs()), [["top_view.png"]], tmp_path)
        with pytest.raises(RuntimeError, match="draws once"):
            drawer.draw(figure_runs(_runs()), [["top_view.png"]], tmp_path)


def test_a_figure_process_that_died_is_reported(tmp_path: Path) -> None:
    import signal

    with FigureProcess(1) as drawer:
        os.kill(drawer._pids[0], signal.SIGKILL)
        with pytest.raises(DanceMpcError, match="figure process ended"):
            drawer.draw(figure_runs(_runs()), [["top_view.png"]], tmp_path)


@given(
    st.dictionaries(st.text(min_size=1, max_size=5), st.floats(0.0, 100.0), max_size=8),
    st.integers(1, 5),
)
def test_lanes_share_the_figures(costs: dict[str, float], lanes: int) -> None:
    """Every name in exactly one group, at most ``lanes`` groups, costliest first in each, and
    each group's last name went to the lightest group at the time: without it, the group weighs
    no more than any other group does in the end (greedy balance)."""
    groups = assign_lanes(costs, lanes)
    names = [n for g in groups for n in g]
    assert sorted(names) == sorted(costs) and len(groups) <= lanes
    assert all(groups)
    load = [sum(costs[n] for n in g) for g in groups]
    for i, group in enumerate(groups):
        assert [costs[n] for n in group] == sorted((costs[n] for n in group), reverse=True)
        before_last = load[i] - costs[group[-1]]
        assert all(before_last <= other + 1e-9 for j, other in enumerate(load) if j != i)


def test_compare_draws_in_the_figure_process_what_it_draws_in_process(tmp_path: Path) -> None:
    """`compare --workers 2` (figure process) and `--workers 1` (all in this process) write the
    same comparison PNGs, byte for byte (solves take no time in the tests: the same data)."""
    scenario = REPO / "experiments" / "ccl_push.yaml"
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        assert main(["compare", str(scenario), "--out", str(out), "--workers", workers, "-q"]) == 0
    assert _pngs(tmp_path / "w2" / "comparison") == _pngs(tmp_path / "w1" / "comparison")
    assert len(_pngs(tmp_path / "w1" / "comparison")) == len(COMPARISON_FIGURES)


def test_compare_leaves_matplotlib_to_the_figure_process(tmp_path: Path) -> None:
    """With worker processes, the command's own process never imports matplotlib (the figure
    process forked at its start does), and numpy, which both need, is imported before the
    fork (once, not in each)."""
    code = (
        "import sys\n"
        "from dancempc import figure_process\n"
        "from dancempc.cli import main\n"
        "start = figure_process.FigureProcess.__init__\n"
        "def recording(self, lanes):\n"
        "    print('numpy before the fork', 'numpy' in sys.modules)\n"
        "    start(self, lanes)\n"
        "figure_process.FigureProcess.__init__ = recording\n"
        "assert main(sys.argv[1:]) == 0\n"
        "print('matplotlib' in sys.modules)\n"
    )
    scenario = REPO / "experiments" / "ccl_push.yaml"
    args = ["compare", str(scenario), "--out", str(tmp_path / "cmp"), "--workers", "2", "-q"]
    out = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=True,
        cwd=REPO, timeout=600,
    )  # fmt: skip
    assert out.stdout.strip().splitlines()[-1] == "False"
    assert "numpy before the fork True" in out.stdout.splitlines()
    assert sorted(p.name for p in (tmp_path / "cmp" / "comparison").glob("*.png")) == sorted(
        COMPARISON_FIGURES
    )


def test_saved_figures_hold_the_drawn_pixels(tmp_path: Path) -> None:
    """save_figures' PNGs (zlib level plots.PNG_COMPRESS_LEVEL) decode to exactly the pixels
    Agg drew, alpha included; and to those of Pillow's default level."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    runs = _stopped_leading_runs()
    saved = plots.save_figures(plots.comparison_figures(runs), tmp_path)
    for path, fig in zip(saved, plots.comparison_figures(runs).values(), strict=True):
        canvas = FigureCanvasAgg(fig)
        fig.set_dpi(plots.DPI)
        canvas.draw()
        drawn = np.asarray(canvas.buffer_rgba())
        with Image.open(path) as image:
            assert image.mode == "RGBA", path.name
            written = np.asarray(image)
        assert np.array_equal(written, drawn), path.name
        default = io.BytesIO()
        Image.fromarray(drawn).save(default, "png")
        assert np.array_equal(np.asarray(Image.open(default)), written), path.name
