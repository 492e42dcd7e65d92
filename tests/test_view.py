"""`dancempc view`: the top-down MP4/GIF replay and the MeshCat HTML, opened in real Chromium."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from functools import cache
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import yaml
from matplotlib.colors import to_rgb
from PIL import Image

from dancempc import config as cfg
from dancempc import simulate, view
from dancempc.cli import main
from tests.conftest import REPO

FAULT = REPO / "experiments" / "faults" / "solver_dual_infeasible.yaml"
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


@cache
def _stopped_run() -> simulate.Run:
    """Paper mode, a forced corrector fault from 1.5 s to the end (2.5 s): stopped for good."""
    data = yaml.safe_load(FAULT.read_text())
    data["safety"]["inject"]["duration_s"] = 2.0
    data["corrector"]["mode"] = "paper"
    return simulate.run(cfg.load_dict(data, base_dir=str(FAULT.parent)))


def _blend(colour: str, alpha: float) -> np.ndarray:
    return 255.0 * (alpha * np.array(to_rgb(colour)) + (1.0 - alpha))


def _share_near(frame: np.ndarray, rgb: np.ndarray, tol: float = 12.0) -> float:
    return float(np.mean(np.all(np.abs(frame[..., :3].astype(float) - rgb) <= tol, axis=-1)))


@pytest.mark.parametrize(("n", "dt", "fps"), [(125, 0.02, 4.0), (1, 0.02, 10.0), (100, 0.01, 30)])
def test_frame_ticks_cover_the_run(n: int, dt: float, fps: float) -> None:
    ticks = view.frame_ticks(n, dt, fps)
    assert ticks[0] == 0 and ticks[-1] == n - 1
    assert np.all(np.diff(ticks) > 0)
    assert np.all(np.diff(ticks)[:-1] == max(1, round(1.0 / (fps * dt))))


def test_topdown_mp4_and_gif_show_the_safety_state(tmp_path: Path) -> None:
    """Both files hold one frame per shown tick; the footprint is yellow (reduced) at the start,
    red (stop) at the end, and never red at the start."""
    run = _stopped_run()
    fps = 4.0
    mp4, gif = view.write_topdown({"paper": run}, tmp_path, fps=fps)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["topdown.gif", "topdown.mp4"]
    n_frames = len(view.frame_ticks(len(run["t_s"]), run.config.dt_s, fps))
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(reader)
    width, height = meta["size"]
    video = [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]
    assert len(video) == n_frames
    with Image.open(gif) as image:
        assert image.n_frames == n_frames
    stop = _blend(view.MODE_COLOURS["stop"], 0.4)
    reduced = _blend(view.MODE_COLOURS["reduced"], 0.4)
    # MP4 is lossy (yuv420p): a tolerance of 12/255 per channel on the blended fill colours.
    assert _share_near(video[0], reduced) > 0.001
    assert _share_near(video[0], stop) < 0.0002
    assert _share_near(video[-1], stop) > 0.001
    assert not np.array_equal(video[0], video[-1])


def _chromium() -> str | None:
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def test_meshcat_html_is_self_contained_and_chromium_draws_the_robot(tmp_path: Path) -> None:
    """The 3D replay loads nothing from the network, and a real headless Chromium renders the
    robot: the torso's orange and the base's green cover part of the screenshot."""
    html = view.write_meshcat_html(_stopped_run(), tmp_path / "replay3d.html")
    text = html.read_text()
    assert "new MeshCat.Viewer" in text
    assert re.search(r"<script[^>]*\bsrc\s*=", text) is None  # the viewer's code is inlined
    assert re.search(r"<link[^>]*\bhref\s*=", text) is None
    browser = _chromium()
    if browser is None:
        pytest.skip(
            f"no Chromium found (looked for {', '.join(CHROMIUM_NAMES)} on PATH); .ci/run "
            "installs Debian's chromium best-effort"
        )
    shot = tmp_path / "shot.png"
    cmd = [
        browser, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader", "--window-size=800,600", "--hide-scrollbars",
        "--virtual-time-budget=4000", f"--user-data-dir={tmp_path / 'profile'}",
        f"--screenshot={shot}", html.as_uri(),
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False,
                          env={**os.environ, "HOME": str(tmp_path)})  # fmt: skip
    assert shot.is_file(), proc.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape == (600, 800, 3)
    torso = view.VIEW_COLOURS["torso"][:3]
    base = view.VIEW_COLOURS["base"][:3]

    def share_hue(rgb: np.ndarray) -> float:
        """Share of pixels whose colour is a shade of ``rgb`` (same direction in RGB space)."""
        p = pixels.astype(float) + 1e-9
        unit = rgb / np.linalg.norm(rgb)
        cos = (p @ unit) / np.linalg.norm(p, axis=-1)
        return float(np.mean((cos > 0.995) & (p.sum(-1) > 60)))

    assert share_hue(torso) > 0.005, "the torso is not drawn"
    assert share_hue(base) > 0.005, "the base is not drawn"


def test_view_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = yaml.safe_load((REPO / "experiments" / "ccl_push.yaml").read_text())
    data.update(duration_s=1.0, plant={"kind": "linear"})
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump(data))
    run_dir = tmp_path / "run"
    assert main(["run", str(tmp_path / "exp.yaml"), "--out", str(run_dir), "-q"]) == 0
    assert main(["view", str(run_dir), "--no-3d", "--fps", "5"]) == 0
    assert {p.name for p in (run_dir / "view").iterdir()} == {"topdown.mp4", "topdown.gif"}
    assert main(["view", str(tmp_path / "nothing")]) == 2
    assert "neither a run directory" in capsys.readouterr().err
    # both outputs skipped: exit 2 and no folder (audit: it made an empty view/, exit 0)
    empty = tmp_path / "none"
    assert main(["view", str(run_dir), "--no-video", "--no-3d", "--out", str(empty)]) == 2
    assert "nothing to write" in capsys.readouterr().err and not empty.exists()


def test_view_overwrites_nothing_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An existing replay file is kept (exit 2 naming it) unless --force; a file as --out is
    refused; a temporary left by a killed view is removed by the next.

    Found by running view twice: the second replaced topdown.mp4 and topdown.gif silently.
    """
    data = yaml.safe_load((REPO / "experiments" / "ccl_push.yaml").read_text())
    data.update(duration_s=0.5, plant={"kind": "linear"})
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump(data))
    run_dir = tmp_path / "run"
    assert main(["run", str(tmp_path / "exp.yaml"), "--out", str(run_dir), "-q"]) == 0
    out = tmp_path / "view"
    out.mkdir()
    mine = out / "topdown.gif"
    mine.write_bytes(b"the user's own gif")
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = out / f".topdown.mp4.tmp-dancempc-{dead.pid}-abcd1234"
    stale.write_bytes(b"half an mp4")
    capsys.readouterr()
    assert main(["view", str(run_dir), "--no-3d", "--fps", "5", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "topdown.gif" in err and "--force" in err
    assert mine.read_bytes() == b"the user's own gif" and not (out / "topdown.mp4").exists()
    assert not stale.exists()
    assert main(["view", str(run_dir), "--no-3d", "--fps", "5", "--out", str(out), "--force"]) == 0
    assert mine.read_bytes()[:6] == b"GIF89a" and (out / "topdown.mp4").stat().st_size > 1000
    assert sorted(p.name for p in out.iterdir()) == ["topdown.gif", "topdown.mp4"]
    assert main(["view", str(run_dir), "--out", str(tmp_path / "exp.yaml")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_view_and_plot_of_a_served_run(tmp_path: Path) -> None:
    """A served run (no ground truth: no true tilt or partner's force) is viewed and plotted
    from the estimates: exit 0, the MP4, GIF and HTML and the four figures written.

    Found by viewing the run directory of ``dancempc serve --imu replay:LOG``: a KeyError on
    ``roll_true_rad`` (a traceback, exit 1) and an empty output folder; ``plot`` raised a
    KeyError on ``human_force_x_n``.
    """
    from dancempc.runtime.serve import serve

    rng = np.random.default_rng(9901)
    n = 1000  # 5 s at 200 Hz: the calibration, then 1 s of ticks
    rows = ["t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"]
    for k in range(n):
        g = 0.01 * rng.standard_normal(3)
        a = np.array([0.0, 0.0, 9.81]) + 0.05 * rng.standard_normal(3)
        rows.append(",".join(repr(float(v)) for v in [k / 200.0, *g, *a]))
    log = tmp_path / "imu.csv"
    log.write_text("\n".join(rows) + "\n")
    data = yaml.safe_load((REPO / "experiments" / "ccl_push.yaml").read_text())
    data.update(plant={"kind": "linear"})
    config = cfg.load_dict(data, base_dir=str(REPO / "experiments"))
    served = tmp_path / "served"
    serve(config, f"replay:{log}", "null:", served, duration_s=1.0, speed=float("inf"))
    assert "roll_true_rad" not in (served / "timeseries.csv").read_text().splitlines()[0]
    assert main(["view", str(served), "--fps", "5", "--out", str(tmp_path / "view")]) == 0
    written = {p.name for p in (tmp_path / "view").iterdir()}
    assert written == {"topdown.mp4", "topdown.gif", "replay3d.html"}
    assert main(["plot", str(served)]) == 0
    assert {p.name for p in served.glob("fig*.png")} == {
        "fig2_attitude.png", "fig3_relative.png", "fig4_trajectory.png", "fig5_timeline.png"
    }  # fmt: skip
