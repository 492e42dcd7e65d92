"""Replays of a run: an animated top-down view (MP4 and GIF) and a 3D MeshCat scene (one HTML file).

Top-down (:func:`write_topdown`): the base footprint and heading coloured by the safety
supervisor's mode, the torso tilt (where the top of the torso is, seen from above), the partner's
force arrow (true and estimated), the music-timed path with its waypoints, the corrected reference
and the trail, and a time and beat counter; a compare directory shows paper and MPC side by side.
Frames are drawn once with matplotlib's Agg canvas (no pyplot) and streamed to ffmpeg (the binary
that ships inside the ``imageio-ffmpeg`` wheel) for the MP4; the GIF is written by Pillow.

3D (:func:`write_meshcat_html`): ``models/dancer.urdf`` in MeshCat through Pinocchio's
``MeshcatVisualizer``, animated with the logged base pose (x, y, theta) and the torso's true waist
angles (a served run has no ground truth: the estimated angles, and no true force arrow in the
top-down view); exported with MeshCat's ``static_html`` as one self-contained file (the viewer's
JavaScript inlined) that plays offline in a browser.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from dancempc.simulate import Run

__all__ = [
    "MODE_COLOURS",
    "frame_ticks",
    "torso_columns",
    "write_meshcat_html",
    "write_topdown",
]

log = logging.getLogger(__name__)

MODE_COLOURS: dict[str, str] = {
    "normal": "#2ca02c",
    "reduced": "#f2c14e",
    "stop": "#d62728",
    "disabled": "#7f7f7f",
}
"""Footprint colour of each safety-supervisor mode."""
FORCE_SCALE_M_PER_N = 0.006
"""Length of the force arrows [m per N]."""
TORSO_TOP_M = 0.85
"""Height of the torso top above the waist used to draw the tilt [m] (models/dancer.urdf)."""
BEATS_PER_BAR = 3
"""Waltz time."""


def frame_ticks(n_ticks: int, dt_s: float, fps: float) -> np.ndarray:
    """Indices of the control ticks shown at ``fps`` frames per second of music time."""
    if n_ticks == 0:
        return np.zeros(0, dtype=int)
    step = max(1, int(round(1.0 / (fps * dt_s))))
    ticks = np.arange(0, n_ticks, step)
    if ticks[-1] != n_ticks - 1:
        ticks = np.append(ticks, n_ticks - 1)
    return ticks


def torso_columns(data: Mapping[str, np.ndarray]) -> tuple[str, str, str]:
    """The roll, pitch and twist columns [rad] the views draw the torso with.

    The true waist angles of a simulated run; a served run (``dancempc serve``) has no ground
    truth, so the estimator's angles.
    """
    if all(f"{a}_true_rad" in data for a in ("roll", "pitch", "twist")):
        return "roll_true_rad", "pitch_true_rad", "twist_true_rad"
    return "roll_rad", "pitch_rad", "twist_rad"


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _footprint(run: Run) -> np.ndarray:
    """Outline of the base in the body frame, (K, 2) [m]."""
    drive = run.config.drive
    if drive.kind == "omni3":
        a = np.linspace(0.0, 2.0 * math.pi, 40)
        r = drive.base_radius_m + drive.wheel_radius_m
        return np.column_stack([r * np.cos(a), r * np.sin(a)])
    hx = drive.half_length_m + drive.wheel_radius_m if drive.kind == "mecanum4" else 0.2
    hy = drive.half_width_m + drive.wheel_radius_m
    return np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy], [hx, hy]])


class _Panel:
    """One run's top-down axes: static path drawn once, moving artists updated per frame."""

    def __init__(self, ax: Axes, run: Run, limits: tuple[float, float, float, float]) -> None:
        from matplotlib.patches import FancyArrow, Polygon

        from dancempc.safety import parse_state

        self.run = run
        d = run.data
        self.d = d
        self.modes = [parse_state(s)[0] for s in d["safety_state"]]
        self.roll, self.pitch, _ = torso_columns(d)
        # the partner's true force: none in a served run (no ground truth on a robot)
        self.true_force = "human_force_x_n" in d and "human_force_y_n" in d
        self.outline = _footprint(run)
        self.tempo = run.config.reference.tempo_bpm
        ax.plot(d["x_des_m"], d["y_des_m"], "k--", lw=1.0, label="music-timed path")
        wp = run.reference.waypoints
        ax.plot(wp[:, 0], wp[:, 1], "ko", ms=3, label="waypoints")
        (self.ref_line,) = ax.plot([], [], color="tab:orange", lw=1.2, label="corrected reference")
        (self.trail,) = ax.plot([], [], color="tab:blue", lw=1.5, label="robot")
        (self.des_dot,) = ax.plot([], [], "kx", ms=7)
        (self.ref_dot,) = ax.plot([], [], "+", color="tab:orange", ms=9)
        self.base = Polygon(self.outline, closed=True, alpha=0.4, ec="k", lw=1.0)
        ax.add_patch(self.base)
        (self.heading,) = ax.plot([], [], "k-", lw=2.0)
        (self.torso,) = ax.plot([], [], "o-", color="tab:purple", ms=6, lw=1.5, label="torso tilt")
        self.arrow: FancyArrow | None = None
        self.arrow_est: FancyArrow | None = None
        self.ax = ax
        self.text = ax.text(
            0.02, 0.98, "", transform=ax.transAxes, va="top", ha="left", fontsize=9,
            family="monospace", bbox={"fc": "white", "alpha": 0.8, "lw": 0},
        )  # fmt: skip
        ax.set_xlim(limits[0], limits[1])
        ax.set_ylim(limits[2], limits[3])
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set(xlabel="x [m]", ylabel="y [m]", title=f"{run.config.name} — {run.mode}")
        ax.legend(loc="lower right", fontsize=7)
        self.moving: list[Any] = [
            self.ref_line, self.trail, self.des_dot, self.ref_dot, self.base, self.heading,
            self.torso, self.text,
        ]  # fmt: skip
        for artist in self.moving:
            artist.set_animated(True)  # drawn per frame over the cached background (blitting)

    def draw(self) -> None:
        """Draw the moving artists (after :meth:`update`) over the restored background."""
        for artist in [*self.moving, self.arrow, self.arrow_est]:
            if artist is not None:
                self.ax.draw_artist(artist)

    def update(self, k: int) -> None:
        from matplotlib.patches import FancyArrow

        d = self.d
        x, y, th = float(d["x_m"][k]), float(d["y_m"][k]), float(d["theta_rad"][k])
        rot = _rot(th)
        self.trail.set_data(d["x_m"][: k + 1], d["y_m"][: k + 1])
        self.ref_line.set_data(d["x_ref_m"][: k + 1], d["y_ref_m"][: k + 1])
        self.des_dot.set_data([d["x_des_m"][k]], [d["y_des_m"][k]])
        self.ref_dot.set_data([d["x_ref_m"][k]], [d["y_ref_m"][k]])
        self.base.set_xy(self.outline @ rot.T + [x, y])
        self.base.set_facecolor(MODE_COLOURS.get(self.modes[k], "white"))
        nose = np.array([x, y]) + rot @ [0.3, 0.0]
        self.heading.set_data([x, nose[0]], [y, nose[1]])
        roll, pitch = float(d[self.roll][k]), float(d[self.pitch][k])
        top = np.array([x, y]) + rot @ (TORSO_TOP_M * np.array([math.sin(pitch), -math.sin(roll)]))
        self.torso.set_data([x, top[0]], [y, top[1]])
        for arrow in (self.arrow, self.arrow_est):
            if arrow is not None:
                arrow.remove()
        true = [d["human_force_x_n"][k], d["human_force_y_n"][k]] if self.true_force else [0, 0]
        force = rot @ np.asarray(true, dtype=float)
        est = rot @ [d["force_x_n"][k], d["force_y_n"][k]]
        self.arrow = self.arrow_est = None
        if np.hypot(*force) > 0.5:
            dx, dy = FORCE_SCALE_M_PER_N * force
            self.arrow = FancyArrow(x, y, dx, dy, width=0.02, color="tab:red", alpha=0.9)
            self.ax.add_patch(self.arrow).set_animated(True)
        if np.hypot(*est) > 0.5:
            dx, dy = FORCE_SCALE_M_PER_N * est
            self.arrow_est = FancyArrow(x, y, dx, dy, width=0.008, color="tab:green", alpha=0.9)
            self.ax.add_patch(self.arrow_est).set_animated(True)
        t = float(d["t_s"][k])
        beat = t * self.tempo / 60.0
        bar, in_bar = divmod(int(beat), BEATS_PER_BAR)
        shown = f"{np.hypot(*force):5.1f} N (est {np.hypot(*est):5.1f})"
        if not self.true_force:
            shown = f"est {np.hypot(*est):5.1f} N"
        self.text.set_text(
            f"t {t:5.2f} s   bar {bar + 1} beat {in_bar + 1}\n|F| {shown}\nsafety {self.modes[k]}"
        )


def _limits(runs: Sequence[Run], margin: float = 0.5) -> tuple[float, float, float, float]:
    xs = np.concatenate([np.r_[r.data["x_m"], r.data["x_des_m"]] for r in runs])
    ys = np.concatenate([np.r_[r.data["y_m"], r.data["y_des_m"]] for r in runs])
    x0, x1, y0, y1 = xs.min() - margin, xs.max() + margin, ys.min() - margin, ys.max() + margin
    half = 0.5 * max(x1 - x0, y1 - y0)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return cx - half, cx + half, cy - half, cy + half


def _frames(runs: Mapping[str, Run], fps: float, dpi: int) -> Iterator[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of the side-by-side top-down view."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    items = list(runs.values())
    fig = Figure(figsize=(5.2 * len(items), 5.6), dpi=dpi, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(1, len(items)))
    limits = _limits(items)
    panels = [_Panel(ax, run, limits) for ax, run in zip(axes, items, strict=True)]
    fig.legend(
        handles=[Patch(color=c, alpha=0.6, label=f"safety: {m}") for m, c in MODE_COLOURS.items()]
        + [Patch(color="tab:red", label="partner's force"),
           Patch(color="tab:green", label="estimated force")],
        loc="outside lower center", ncols=6, fontsize=7,
    )  # fmt: skip
    canvas.draw()  # lay out once (constrained layout), then keep it fixed
    fig.set_layout_engine("none")
    canvas.draw()  # the static background (paths, axes, legends): drawn once, restored per frame
    background = canvas.copy_from_bbox(fig.bbox)
    n_ticks = max(len(r.data["t_s"]) for r in items)
    dt = items[0].config.dt_s
    for k in frame_ticks(n_ticks, dt, fps):
        canvas.restore_region(background)
        for panel in panels:
            panel.update(min(int(k), len(panel.d["t_s"]) - 1))
            panel.draw()
        rgba = np.asarray(canvas.buffer_rgba())
        yield np.ascontiguousarray(rgba[..., :3])


def write_topdown(
    runs: Mapping[str, Run], out_dir: str | Path, fps: float = 10.0, dpi: int = 90
) -> list[Path]:
    """Write ``topdown.mp4`` and ``topdown.gif`` of one run or of paper and MPC side by side.

    Each file is written to a temporary name and renamed when complete.
    """
    import imageio_ffmpeg
    from PIL import Image

    from dancempc.rundir import respect_umask, temporary_path

    out_dir = Path(out_dir)
    mp4, gif = out_dir / "topdown.mp4", out_dir / "topdown.gif"
    # named as every command's temporaries: one left by a killed view is removed by the next
    tmp_mp4, tmp_gif = temporary_path(mp4), temporary_path(gif)
    try:
        writer = None
        gif_frames: list[Image.Image] = []
        for frame in _frames(runs, fps, dpi):
            if writer is None:
                height, width = frame.shape[:2]
                writer = imageio_ffmpeg.write_frames(
                    str(tmp_mp4), (width, height), fps=fps, macro_block_size=1,
                    output_params=["-y", "-f", "mp4"], ffmpeg_log_level="error",
                )  # fmt: skip
                writer.send(None)
            writer.send(frame)
            image = Image.fromarray(frame)
            image = image.resize((frame.shape[1] // 2, frame.shape[0] // 2))
            gif_frames.append(image.quantize(colors=64))
        if writer is not None:
            writer.close()
        if gif_frames:
            gif_frames[0].save(
                tmp_gif, format="GIF", save_all=True, append_images=gif_frames[1:],
                duration=int(round(1000.0 / fps)), loop=0,
            )  # fmt: skip
        for tmp, final in ((tmp_mp4, mp4), (tmp_gif, gif)):
            respect_umask(tmp)
            os.replace(tmp, final)
    except BaseException:
        tmp_mp4.unlink(missing_ok=True)
        tmp_gif.unlink(missing_ok=True)
        raise
    return [mp4, gif]


_BASE_COLOUR = np.array([0.20, 0.62, 0.30, 1.0])
_TORSO_COLOUR = np.array([0.95, 0.45, 0.10, 1.0])
VIEW_COLOURS = {"base": _BASE_COLOUR, "torso": _TORSO_COLOUR}
"""RGBA of the base and the torso in the 3D replay (the URDF has no materials)."""


def _configurations(run: Run, model: Any, ticks: np.ndarray) -> list[np.ndarray]:
    """Pinocchio configurations [x, y, cos th, sin th, roll, pitch, twist] of the given ticks."""
    d = run.data
    qs = []
    for k in ticks:
        q = np.zeros(model.nq)
        th = float(d["theta_rad"][k])
        q[:4] = [d["x_m"][k], d["y_m"][k], math.cos(th), math.sin(th)]
        joints = ("waist_roll", "waist_pitch", "waist_twist")
        for name, column in zip(joints, torso_columns(d), strict=True):
            if model.existJointName(name):
                q[model.joints[model.getJointId(name)].idx_q] = float(d[column][k])
        qs.append(q)
    return qs


def write_meshcat_html(run: Run, path: str | Path, fps: float = 25.0) -> Path:
    """Write the 3D replay of one run as a self-contained HTML file; return its path.

    MeshCat's scene server runs as a local subprocess (127.0.0.1 only) while the scene is built
    and is stopped afterwards; nothing is fetched from the network, then or when the file plays.
    """
    import meshcat
    import meshcat.animation
    import meshcat.geometry as g
    import pinocchio as pin
    from pinocchio.visualize import MeshcatVisualizer

    from dancempc.rundir import respect_umask, temporary_path

    path = Path(path)
    urdf = run.config.resolve_path(run.config.plant.pinocchio.urdf)
    model = pin.buildModelFromUrdf(str(urdf), pin.JointModelPlanar())
    visual = pin.buildGeomFromUrdf(model, str(urdf), pin.GeometryType.VISUAL)
    torso_joints = {model.getJointId(n) for n in ("waist_roll", "waist_pitch", "waist_twist")}
    for obj in visual.geometryObjects:
        obj.meshColor = _TORSO_COLOUR if obj.parentJoint in torso_joints else _BASE_COLOUR
    ticks = frame_ticks(len(run.data["t_s"]), run.config.dt_s, fps)
    with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints its URL
        viewer = meshcat.Visualizer()
    try:
        viz = MeshcatVisualizer(model, visual.copy(), visual)
        viz.initViewer(viewer=viewer)
        viz.loadViewerModel(rootNodeName="dancer")
        d = run.data
        path_xyz = np.vstack([d["x_des_m"], d["y_des_m"], np.full(len(d["t_s"]), 0.005)])
        viewer["path/desired"].set_object(
            g.Line(g.PointsGeometry(path_xyz.astype(np.float32)),
                   g.LineBasicMaterial(color=0x222222, linewidth=2))
        )  # fmt: skip
        viz.display(_configurations(run, model, ticks[:1])[0])
        animation = meshcat.animation.Animation(default_framerate=fps)
        for i, q in enumerate(_configurations(run, model, ticks)):
            with animation.at_frame(viewer, i) as frame:
                viz.viewer = frame
                try:
                    viz.display(q)
                finally:
                    viz.viewer = viewer
        viewer.set_animation(animation, play=True, repetitions=1)
        html = viewer.static_html()
    finally:
        process = getattr(viewer.window, "server_proc", None)
        if process is not None:
            process.kill()
            process.wait()
    tmp = temporary_path(path)
    try:
        with tmp.open("x") as handle:
            handle.write(html)
        respect_umask(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    log.info("wrote %s (%d frames)", path, len(ticks))
    return path
