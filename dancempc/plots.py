"""Figures: the paper's Fig. 2-4 for one run, and paper-vs-MPC overlays for a comparison.

Angles are plotted in degrees (the only place outside configs where degrees appear).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

if TYPE_CHECKING:
    from dancempc.simulate import Run

__all__ = ["comparison_figures", "run_figures"]

_MODE_STYLE: dict[str, dict[str, Any]] = {
    "paper": {"color": "tab:red"},
    "mpc": {"color": "tab:blue"},
}


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fig_angles(run: Run, path: Path, suffix: str, ylabel: str, title: str) -> Path:
    d = run.data
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name in ("roll", "pitch", "twist"):
        ax.plot(d["t_s"], np.rad2deg(d[f"{name}{suffix}"]), label=name)
    ax.set(xlabel="time [s]", ylabel=ylabel, title=f"{title} — {run.config.name}")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def fig_attitude(run: Run, path: Path) -> Path:
    """Fig. 2: estimated attitude angles (roll, pitch, twist) over time."""
    return _fig_angles(run, path, "_rad", "angle [deg]", "Attitude angles")


def fig_relative(run: Run, path: Path) -> Path:
    """Fig. 3: relative angles after calibration and the jitter threshold."""
    return _fig_angles(
        run, path, "_rel_rad", "relative angle [deg]", "Relative angles after the threshold"
    )


def fig_trajectory(run: Run, path: Path) -> Path:
    """Fig. 4: desired vs corrected trajectory (top view) with the waypoints."""
    d = run.data
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.plot(d["x_des_m"], d["y_des_m"], "k--", label="desired")
    ax.plot(d["x_ref_m"], d["y_ref_m"], color="tab:orange", label="corrected reference")
    ax.plot(d["x_m"], d["y_m"], color="tab:blue", label="robot")
    wp = run.reference.waypoints
    ax.plot(wp[:, 0], wp[:, 1], "ko", ms=4, label="waypoints")
    wc = run.waypoints_corrected
    ax.plot(
        wc[:, 0], wc[:, 1], "o", mfc="none", color="tab:orange", ms=6, label="shifted waypoints"
    )
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"Trajectory — {run.config.name} ({run.mode})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def run_figures(run: Run, out_dir: Path) -> list[Path]:
    """Write the paper's Fig. 2, 3 and 4 for one run; return their paths."""
    return [
        fig_attitude(run, out_dir / "fig2_attitude.png"),
        fig_relative(run, out_dir / "fig3_relative.png"),
        fig_trajectory(run, out_dir / "fig4_trajectory.png"),
    ]


def comparison_figures(runs: dict[str, Run], out_dir: Path) -> list[Path]:
    """Overlay figures of paper vs MPC on the same scenario; return their paths."""
    paths = []
    first = next(iter(runs.values()))
    name = first.config.name

    fig, ax = plt.subplots(figsize=(6, 6))
    d0 = first.data
    ax.plot(d0["x_des_m"], d0["y_des_m"], "k--", label="desired (music-timed)")
    wp = first.reference.waypoints
    ax.plot(wp[:, 0], wp[:, 1], "ko", ms=4, label="waypoints")
    for mode, r in runs.items():
        ax.plot(r.data["x_m"], r.data["y_m"], label=mode, **_MODE_STYLE.get(mode, {}))
    if first.config.human.kind == "leading" and first.config.human.leading is not None:
        from dancempc.human import LeadingPartner

        partner = LeadingPartner(first.config.human.leading, first.reference, [])
        hp = np.array([partner.intended_position(t) for t in d0["t_s"]])
        ax.plot(hp[:, 0], hp[:, 1], ":", color="tab:green", label="partner's path")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"Top view — {name}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir / "top_view.png"))

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for mode, r in runs.items():
        style = _MODE_STYLE.get(mode, {})
        speed = np.hypot(r.data["vx_cmd_mps"], r.data["vy_cmd_mps"])
        axes[0].plot(r.data["t_s"], speed, label=f"{mode} commanded speed", **style)
        axes[1].plot(r.data["t_s"], r.data["wheel_speed_ratio_max"], label=f"{mode} speed", **style)
        axes[1].plot(
            r.data["t_s"], r.data["wheel_accel_ratio_max"], ":", label=f"{mode} accel", **style
        )
    axes[0].axhline(first.config.corrector.mpc.speed_limit_mps, color="k", lw=0.8, ls="--")
    axes[0].set(ylabel="speed [m/s]")
    axes[1].axhline(1.0, color="k", lw=0.8, ls="--", label="limit")
    axes[1].set(xlabel="time [s]", ylabel="max wheel / limit [-]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir / "velocity_wheels.png"))

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for mode, r in runs.items():
        style = _MODE_STYLE.get(mode, {})
        f = np.hypot(r.data["human_force_x_n"], r.data["human_force_y_n"])
        axes[0].plot(r.data["t_s"], f, label=f"{mode} |F| applied", **style)
        axes[1].plot(r.data["t_s"], np.rad2deg(r.data["pitch_rel_rad"]), label=mode, **style)
        axes[2].plot(r.data["t_s"], 1e6 * r.data["solve_time_s"], label=mode, **style)
    axes[0].set(ylabel="handle force [N]")
    axes[1].set(ylabel="torso pitch (rel.) [deg]")
    axes[2].set(xlabel="time [s]", ylabel="solve time [µs]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir / "force_pitch_solve.png"))
    return paths
