"""Figures: the paper's Fig. 2-4 and a timeline for one run, paper-vs-MPC overlays for a comparison.

Every function returns :class:`matplotlib.figure.Figure` objects and never touches pyplot, so
importing this module does not select a backend (a notebook keeps its own) and figures need no
closing; the caller saves them (:func:`save_figures`). Angles are plotted in degrees (the only
place outside configs where degrees appear).

Time axes are shaded with the safety supervisor's mode (:data:`SAFETY_COLOURS`: reduced speed,
stop) and mark the corrector's fallback ticks; a run that did not end well says so in its titles
(:mod:`dancempc.outcome`).
"""

from __future__ import annotations

import io
import os
import tempfile
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from dancempc.figure_process import COMPARISON_FIGURES, FigureRun, figure_runs
from dancempc.outcome import Outcome, judge

if TYPE_CHECKING:
    from dancempc.simulate import Run

__all__ = [
    "COMPARISON_FIGURES",
    "RUN_FIGURES",
    "SAFETY_COLOURS",
    "SIGN_NOTE",
    "comparison_figures",
    "fig_attitude",
    "fig_relative",
    "fig_timeline",
    "fig_trajectory",
    "run_figures",
    "save_figures",
    "tracking_error_m",
    "warm_up",
]

SIGN_NOTE = (
    "REP-103: a forward lean (a push from behind) is +pitch; the paper's Figs. 2-3 plot"
    " it as -pitch"
)
"""The caption note of Fig. 2/3 (docs/frames.md, Conventions)."""

_MODE_STYLE: dict[str, dict[str, Any]] = {
    "paper": {"color": "tab:red"},
    "paper_feedback": {"color": "tab:orange"},
    "mpc": {"color": "tab:blue"},
}
SAFETY_COLOURS: dict[str, str] = {
    "reduced": "#f2c14e",
    "stop": "#d62728",
    "disabled": "#7f7f7f",
}
"""Shading of each supervisor mode (``normal`` is not shaded)."""
_FALLBACK_COLOUR = "#9467bd"
DPI = 110
PNG_COMPRESS_LEVEL = 3
"""zlib level of the saved PNGs: the same pixels as Pillow's default (6), written in about 55 %
of its time (force_pitch_solve.png 72 -> 40 ms) for about 10 % more bytes."""
RUN_FIGURES = ("fig2_attitude.png", "fig3_relative.png", "fig4_trajectory.png", "fig5_timeline.png")
"""File names of :func:`run_figures` (a run directory's figures)."""
_TITLE_LINE_IN = 0.21
"""Height of one line of an axes title (12 pt, matplotlib's default "large") [in]."""
_CHAR_IN = 0.075
"""Mean width of one character of 10 pt DejaVu Sans, matplotlib's default font [in]."""


def _fixed_layout(
    fig: Figure,
    title: str,
    *,
    left_in: float = 0.75,
    right_in: float = 0.2,
    bottom_in: float = 0.55,
    hspace: float | None = None,
) -> None:
    """Fixed margins [in], the top one grown by the title's lines: no layout engine.

    A layout engine (tight or constrained) makes ``savefig`` draw every figure twice, once to
    measure the text and once to render it, and the measuring is most of a figure's cost;
    these figures have known contents, so their margins are set once here instead.
    """
    width, height = fig.get_size_inches()
    top_in = 0.2 + _TITLE_LINE_IN * (title.count("\n") + 1)
    fig.subplots_adjust(
        left=left_in / width,
        right=1.0 - right_in / width,
        bottom=bottom_in / height,
        top=1.0 - top_in / height,
        hspace=hspace,
    )


def _set_title(ax: Axes, text: str) -> None:
    """The axes' title just above it (``y=1``: not moved to clear top ticks, which are none).

    Matplotlib otherwise measures every axis's tick labels at each draw to place the title.
    """
    ax.set_title(text, y=1.0)


def _strip_left_in(names: list[str]) -> float:
    """Left margin [in] that fits the safety strip's mode names and the other axes' labels."""
    return max(0.8, 0.45 + _CHAR_IN * max(len(n) for n in names))


def tracking_error_m(data: Mapping[str, np.ndarray]) -> np.ndarray:
    """Distance of the base to the music-timed desired path at each tick [m] (``track_rms_m``)."""
    return np.hypot(
        np.asarray(data["x_m"], float) - np.asarray(data["x_des_m"], float),
        np.asarray(data["y_m"], float) - np.asarray(data["y_des_m"], float),
    )


def _outcome(run: Run) -> Outcome:
    return judge(run.data, run.config.dt_s)


def _title(text: str, run: Run, width_in: float, outcome: Outcome | None = None) -> str:
    outcome = outcome or _outcome(run)
    title = f"{text} — {run.config.name} ({run.mode})"
    return title if outcome.ok else f"{title}\n{_wrap(outcome.summary, width_in)}"


def _wrap(text: str, width_in: float) -> str:
    """``text`` broken into lines of a 12 pt title that fit in ``width_in`` [in]."""
    return textwrap.fill(text, max(30, int(width_in / (1.2 * _CHAR_IN))))


def _title_width_in(fig_width_in: float, left_in: float = 0.75, right_in: float = 0.2) -> float:
    """Room for an axes title [in]: it is centred on the axes, so the wider margin bounds it."""
    return fig_width_in - 2.0 * max(left_in, right_in) + 2.0 * min(left_in, right_in) - 0.1


def _shade(ax: Axes, outcome: Outcome, ymin: float = 0.0, ymax: float = 1.0) -> None:
    """Shade the supervisor's reduced/stop spans and mark fallback ticks on a time axis."""
    for start, end in outcome.spans.get("fallback", []):
        ax.axvspan(start, end, ymin=ymin, ymax=ymax, color=_FALLBACK_COLOUR, alpha=0.35, lw=0)
    for mode, alpha in (("reduced", 0.25), ("stop", 0.45)):
        for start, end in outcome.spans.get(mode, []):
            ax.axvspan(
                start, end, ymin=ymin, ymax=ymax, color=SAFETY_COLOURS[mode], alpha=alpha, lw=0
            )


def _shading_legend() -> list[Patch]:
    return [
        Patch(color=SAFETY_COLOURS["reduced"], alpha=0.4, label="reduced speed"),
        Patch(color=SAFETY_COLOURS["stop"], alpha=0.4, label="safety stop"),
        Patch(color=_FALLBACK_COLOUR, alpha=0.5, label="fallback"),
    ]


def _fig_angles(run: Run, suffix: str, ylabel: str, title: str) -> Figure:
    d = run.data
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    for name in ("roll", "pitch", "twist"):
        ax.plot(d["t_s"], np.rad2deg(d[f"{name}{suffix}"]), label=name)
    _shade(ax, _outcome(run))
    text = _title(title, run, _title_width_in(7))
    ax.set(xlabel="time [s]", ylabel=ylabel)
    _set_title(ax, text)
    _fixed_layout(fig, text)
    ax.text(0.01, 0.02, SIGN_NOTE, transform=ax.transAxes, fontsize=7, color="0.35")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def fig_attitude(run: Run) -> Figure:
    """Fig. 2: estimated attitude angles (roll, pitch, twist) over time."""
    return _fig_angles(run, "_rad", "angle [deg]", "Attitude angles")


def fig_relative(run: Run) -> Figure:
    """Fig. 3: relative angles after calibration and the jitter threshold."""
    return _fig_angles(run, "_rel_rad", "relative angle [deg]", "Relative angles after threshold")


def fig_trajectory(run: Run) -> Figure:
    """Fig. 4: desired vs corrected trajectory (top view) with the waypoints."""
    d = run.data
    fig = Figure(figsize=(5.5, 5.5))
    ax = fig.subplots()
    ax.plot(d["x_des_m"], d["y_des_m"], "k--", label="desired")
    ax.plot(d["x_ref_m"], d["y_ref_m"], color="tab:orange", label="corrected reference")
    ax.plot(d["x_m"], d["y_m"], color="tab:blue", label="robot")
    wp = run.reference.waypoints
    ax.plot(wp[:, 0], wp[:, 1], "ko", ms=4, label="waypoints")
    wc = run.waypoints_corrected
    ax.plot(
        wc[:, 0], wc[:, 1], "o", mfc="none", color="tab:orange", ms=6, label="shifted waypoints"
    )
    outcome = _outcome(run)
    if outcome.stop_time_s is not None:
        k = int(np.argmax(np.asarray(d["t_s"]) >= outcome.stop_time_s))
        ax.plot(d["x_m"][k], d["y_m"][k], "X", color=SAFETY_COLOURS["stop"], ms=10,
                label=f"safety stop ({outcome.stop_time_s:.2f} s)")  # fmt: skip
    text = _title("Trajectory", run, _title_width_in(5.5), outcome)
    ax.set(xlabel="x [m]", ylabel="y [m]")
    _set_title(ax, text)
    ax.set_aspect("equal", adjustable="datalim")
    _fixed_layout(fig, text)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _force_norms(
    d: Mapping[str, np.ndarray],
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """|F| applied (None in a served run: no ground truth on a robot), mapped and spring law."""
    true = None
    if "human_force_x_n" in d and "human_force_y_n" in d:
        true = np.hypot(d["human_force_x_n"], d["human_force_y_n"])
    mapped = np.hypot(d["force_x_n"], d["force_y_n"])
    spring = np.hypot(d["spring_force_x_n"], d["spring_force_y_n"])
    return true, mapped, spring


def fig_timeline(run: Run) -> Figure:
    """Estimated vs true force, tracking error, solve time against its budget, safety state."""
    d = run.data
    t = d["t_s"]
    outcome = _outcome(run)
    fig = Figure(figsize=(8, 8.5))
    axes = fig.subplots(
        4, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2, 2, 0.6]}, squeeze=True
    )
    true, mapped, spring = _force_norms(d)
    if true is not None:
        axes[0].plot(t, true, color="k", lw=1.2, label="true |F| (applied by the person)")
    axes[0].plot(t, mapped, color="tab:green", label="estimated |F|, eq. 12 (saturating)")
    axes[0].plot(t, spring, color="tab:purple", ls="--", label="estimated |F|, spring law")
    axes[0].set(ylabel="handle force [N]")
    error = tracking_error_m(d)
    axes[1].plot(t, 100.0 * error, color="tab:blue", label="to the desired path")
    axes[1].plot(
        t, 100.0 * np.hypot(d["x_m"] - d["x_ref_m"], d["y_m"] - d["y_ref_m"]),
        color="tab:orange", lw=0.9, label="to the corrected reference",
    )  # fmt: skip
    axes[1].set(ylabel="tracking error [cm]")
    budget = run.config.solver.time_budget_s
    axes[2].plot(t, 1e3 * np.asarray(d["solve_time_s"], float), color="tab:gray", lw=0.8,
                 label="solve time")  # fmt: skip
    axes[2].axhline(1e3 * budget, color="tab:red", ls="--", lw=1.0,
                    label=f"budget {1e3 * budget:g} ms")  # fmt: skip
    axes[2].set(ylabel="solve time [ms]")
    axes[2].set_yscale("symlog", linthresh=0.1)
    axes[2].set_ylim(bottom=0.0)
    for ax in axes[:3]:
        _shade(ax, outcome)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    _state_strip(axes[3], {run.mode: outcome})
    axes[3].set(xlabel="time [s]")
    left_in = _strip_left_in([run.mode])
    text = _title("Timeline", run, _title_width_in(8, left_in), outcome)
    _set_title(axes[0], text)
    _shading_legend_below(fig)
    _fixed_layout(fig, text, left_in=left_in, bottom_in=0.85, hspace=0.12)
    return fig


def _shading_legend_below(fig: Figure) -> None:
    """The shading's legend centred under the axes (in the bottom margin)."""
    fig.legend(
        handles=_shading_legend(), loc="lower center", bbox_to_anchor=(0.5, 0.01), ncols=3,
        fontsize=7,
    )  # fmt: skip


def _state_strip(ax: Axes, outcomes: Mapping[str, Outcome]) -> None:
    """One row per mode: the supervisor's state as colour (blank = normal)."""
    names = list(outcomes)
    for row, name in enumerate(names):
        lo, hi = row / len(names), (row + 1) / len(names)
        _shade(ax, outcomes[name], lo + 0.05 / len(names), hi - 0.05 / len(names))
    ax.set_yticks([(i + 0.5) / len(names) for i in range(len(names))], names)
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("safety")
    ax.grid(alpha=0.3, axis="x")


def run_figures(run: Run) -> dict[str, Figure]:
    """The figures of one run by file name: the paper's Fig. 2, 3 and 4 and the timeline."""
    drawn = (fig_attitude(run), fig_relative(run), fig_trajectory(run), fig_timeline(run))
    return dict(zip(RUN_FIGURES, drawn, strict=True))


def _label(mode: str, outcome: Outcome) -> str:
    return mode if outcome.ok else f"{mode} ({outcome.status})"


def comparison_figures(
    runs: Mapping[str, Run | FigureRun], names: Sequence[str] = COMPARISON_FIGURES
) -> dict[str, Figure]:
    """Overlay figures of every mode on the same scenario, by file name (those in ``names``).

    ``runs`` are runs or their figure data (:class:`~dancempc.figure_process.FigureRun`, which a
    process without the simulation's modules unpickles); the top view draws the first run's
    leading partner, if any.

    Raises
    ------
    ValueError
        For a name not in :data:`COMPARISON_FIGURES`.
    """
    unknown = [n for n in names if n not in COMPARISON_FIGURES]
    if unknown:
        raise ValueError(f"no comparison figure {unknown}; there are {list(COMPARISON_FIGURES)}")
    views = figure_runs(runs)
    outcomes = {mode: r.outcome for mode, r in views.items()}
    drawers = dict(zip(COMPARISON_FIGURES, _COMPARISON_DRAWERS, strict=True))
    return {name: drawers[name](views, outcomes) for name in names}


def _notes(outcomes: Mapping[str, Outcome], width_in: float) -> str:
    """The title lines of the modes that did not end well."""
    notes = [_wrap(f"{m}: {o.summary}", width_in) for m, o in outcomes.items() if not o.ok]
    return "".join(f"\n{n}" for n in notes)


def _fig_top_view(runs: Mapping[str, FigureRun], outcomes: Mapping[str, Outcome]) -> Figure:
    first = next(iter(runs.values()))
    fig = Figure(figsize=(6, 6))
    ax = fig.subplots()
    d0 = first.data
    ax.plot(d0["x_des_m"], d0["y_des_m"], "k--", label="desired (music-timed)")
    wp = first.waypoints
    ax.plot(wp[:, 0], wp[:, 1], "ko", ms=4, label="waypoints")
    for mode, r in runs.items():
        style = _MODE_STYLE.get(mode, {})
        ax.plot(r.data["x_m"], r.data["y_m"], label=_label(mode, outcomes[mode]), **style)
        if outcomes[mode].stop_time_s is not None:
            k = int(np.argmax(np.asarray(r.data["t_s"]) >= outcomes[mode].stop_time_s))
            ax.plot(r.data["x_m"][k], r.data["y_m"][k], "X", ms=10, **style)
    hp = first.partner_path_m
    if hp is not None:
        ax.plot(hp[:, 0], hp[:, 1], ":", color="tab:green", label="partner's path")
    text = f"Top view — {first.name}{_notes(outcomes, _title_width_in(6))}"
    ax.set(xlabel="x [m]", ylabel="y [m]")
    _set_title(ax, text)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _fixed_layout(fig, text)
    return fig


def _fig_velocity_wheels(runs: Mapping[str, FigureRun], outcomes: Mapping[str, Outcome]) -> Figure:
    first = next(iter(runs.values()))
    fig = Figure(figsize=(7, 5))
    axes = fig.subplots(2, 1, sharex=True)
    for mode, r in runs.items():
        style = _MODE_STYLE.get(mode, {})
        speed = np.hypot(r.data["vx_cmd_mps"], r.data["vy_cmd_mps"])
        axes[0].plot(r.data["t_s"], speed, label=f"{mode} commanded speed", **style)
        axes[1].plot(r.data["t_s"], r.data["wheel_speed_ratio_max"], label=f"{mode} speed", **style)
        axes[1].plot(
            r.data["t_s"], r.data["wheel_accel_ratio_max"], ":", label=f"{mode} accel", **style
        )
    axes[0].axhline(first.speed_limit_mps, color="k", lw=0.8, ls="--")
    text = f"Velocity and wheels — {first.name}{_notes(outcomes, _title_width_in(7))}"
    axes[0].set(ylabel="speed [m/s]")
    _set_title(axes[0], text)
    axes[1].axhline(1.0, color="k", lw=0.8, ls="--", label="limit")
    axes[1].set(xlabel="time [s]", ylabel="max wheel / limit [-]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    _fixed_layout(fig, text, hspace=0.1)
    return fig


def _fig_force_pitch_solve(
    runs: Mapping[str, FigureRun], outcomes: Mapping[str, Outcome]
) -> Figure:
    first = next(iter(runs.values()))
    fig = Figure(figsize=(8, 10))
    axes = fig.subplots(
        5, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2, 2, 2, 0.9]}, squeeze=True
    )
    for mode, r in runs.items():
        style = _MODE_STYLE.get(mode, {})
        true, mapped, _ = _force_norms(r.data)
        if true is not None:
            axes[0].plot(r.data["t_s"], true, label=f"{mode} true |F|", **style)
        axes[0].plot(r.data["t_s"], mapped, ls="--", lw=0.9, label=f"{mode} estimated", **style)
        axes[1].plot(r.data["t_s"], 100.0 * tracking_error_m(r.data), label=mode, **style)
        axes[2].plot(r.data["t_s"], np.rad2deg(r.data["pitch_rel_rad"]), label=mode, **style)
        axes[3].plot(r.data["t_s"], 1e3 * np.asarray(r.data["solve_time_s"], float),
                     lw=0.8, label=mode, **style)  # fmt: skip
    budget = first.time_budget_s
    axes[3].axhline(1e3 * budget, color="k", ls="--", lw=1.0, label=f"budget {1e3 * budget:g} ms")
    axes[3].set_yscale("symlog", linthresh=0.1)
    axes[3].set_ylim(bottom=0.0)
    left_in = _strip_left_in(list(runs))
    notes = _notes(outcomes, _title_width_in(8, left_in))
    text = f"Force, tracking, solve time — {first.name}{notes}"
    axes[0].set(ylabel="handle force [N]")
    _set_title(axes[0], text)
    axes[1].set(ylabel="tracking error [cm]")
    axes[2].set(ylabel="torso pitch (rel.) [deg]")
    axes[3].set(ylabel="solve time [ms]")
    for ax in axes[:4]:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    _state_strip(axes[4], outcomes)
    axes[4].set(xlabel="time [s]")
    _shading_legend_below(fig)
    _fixed_layout(fig, text, left_in=left_in, bottom_in=0.85, hspace=0.12)
    return fig


_COMPARISON_DRAWERS = (_fig_top_view, _fig_velocity_wheels, _fig_force_pitch_solve)
"""The function drawing each of :data:`COMPARISON_FIGURES`, in that order."""


def warm_up() -> None:
    """Load what a process's first figure loads, without drawing a figure of its own to disk.

    The fonts at the sizes these figures use (found and opened once a process), mathtext's
    parser (built on the first symlog tick label, a tenth of a second) and the text metrics:
    ``dancempc compare`` calls it while its runs go, so that the figure workers it forks next
    start with them instead of each paying for them again. Changes no figure drawn later.
    """
    fig = Figure(figsize=(2.0, 2.0))
    ax = fig.subplots()
    ax.plot([0.0, 1.0], [0.0, 20.0], label="warm-up")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set(xlabel="time [s]", ylabel="solve time [ms]")
    _set_title(ax, "warm-up")
    ax.legend(fontsize=7)
    ax.text(0.0, 0.0, "7 pt", fontsize=7)
    ax.text(0.5, 0.5, "8 pt", fontsize=8)
    # an Agg draw and a PNG, in memory
    fig.savefig(io.BytesIO(), dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})


def save_figures(figures: Mapping[str, Figure], out_dir: str | Path) -> list[Path]:
    """Save each figure as ``out_dir/<name>``, atomically (temporary name, then rename)."""
    from dancempc.rundir import respect_umask

    out_dir = Path(out_dir)
    paths = []
    for name, fig in figures.items():
        path = out_dir / name
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=path.suffix, dir=out_dir)
        os.close(fd)
        try:
            if path.suffix == ".png":
                fig.savefig(tmp, dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
            else:
                fig.savefig(tmp, dpi=DPI)
            respect_umask(tmp)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        paths.append(path)
    return paths
