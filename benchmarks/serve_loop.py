"""The served loop's tick time, deadline misses and drift, with `sim-robot` as the robot.

Runs ``dancempc sim-robot`` in its own process and ``dancempc serve`` against it over UDP on
127.0.0.1 for ``--duration`` seconds of music per case, and prints, per case, the tick time
(median, p99, max), the deadline misses, the period and ``music_lag_s`` (wall time minus music
time: how far the loop fell behind the beat). Cases: paper and MPC mode at 50 Hz with the grid
pacer, MPC with ``loop_rate_limiters``' RateLimiter, and the paper mode at 1 kHz. Then how far
each pacer falls behind the music over 5 s of light ticks (``--no-served``: only this and the
next part), and the cost of the MCAP log per tick: this package's CDR encoder vs
``mcap-ros2-support``'s.

    .venv/bin/python benchmarks/serve_loop.py [--duration 10] [--json] [--json-out FILE]

On a shared machine, say so next to the numbers: the tick-time median is robust to load, the p99
and the misses are not.
"""

from __future__ import annotations

import argparse
import json
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from _out import write_json

ROOT = Path(__file__).resolve().parent.parent


def _start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "dancempc.cli", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip


def _wait_line(proc: subprocess.Popen[str], prefix: str) -> str:
    end = time.monotonic() + 300
    assert proc.stdout is not None
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], 1.0)
        if ready:
            line = proc.stdout.readline()
            if line.startswith(prefix):
                return line[len(prefix) :].strip()
            if not line:
                break
    raise RuntimeError(f"no {prefix!r} from {proc.args}")


def served_case(
    name: str, updates: dict, mode: str, pacer: str, duration: float, tmp: Path
) -> dict:
    data = yaml.safe_load((ROOT / "experiments/ccl_push.yaml").read_text())
    for key, value in updates.items():
        node = data
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    data["duration_s"] = duration
    exp = tmp / f"{name}.yaml"
    exp.write_text(yaml.safe_dump(data))
    out = tmp / name
    serve = _start(
        ["serve", str(exp), "--mode", mode, "--imu", "udp://127.0.0.1:0", "--drive", "reply:",
         "--pacer", pacer, "--out", str(out)]
    )  # fmt: skip
    address = _wait_line(serve, "imu: listening on ")
    robot = _start(
        ["sim-robot", str(exp), "--imu-to", address, "--drive-from", "udp://127.0.0.1:0",
         "--duration", str(duration + 600)]
    )  # fmt: skip
    _, err = serve.communicate(timeout=duration + 600)
    robot.send_signal(signal.SIGTERM)
    robot.communicate(timeout=120)
    if serve.returncode != 0:
        raise RuntimeError(err)
    m = json.loads((out / "metrics.json").read_text())
    return {
        "case": name,
        "ticks": m["ticks"],
        "tick_median_us": 1e6 * m["tick_time_median_s"],
        "tick_p99_us": 1e6 * m["tick_time_p99_s"],
        "tick_max_us": 1e6 * m["tick_time_max_s"],
        "misses": m["deadline_misses"],
        "miss_fraction": m["deadline_miss_fraction"],
        "period_median_ms": 1e3 * m["period_median_s"],
        "music_lag_ms": 1e3 * m["music_lag_s"],
    }


def mcap_cost(n: int = 500) -> dict:
    from mcap_ros2._dynamic import serialize_dynamic

    from dancempc.runtime import mcaplog

    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(n):
        v = rng.normal(size=6).tolist()
        mcaplog.encode_twist_stamped(1.0, "base_link", v[:3], v[3:])
        mcaplog.encode_pose_stamped(1.0, "odom", v[:3], v[2:])
    ours = (time.perf_counter() - t) / n
    twist = serialize_dynamic(
        "geometry_msgs/msg/TwistStamped", mcaplog.MSGDEFS["geometry_msgs/msg/TwistStamped"]
    )["geometry_msgs/msg/TwistStamped"]
    pose = serialize_dynamic(
        "geometry_msgs/msg/PoseStamped", mcaplog.MSGDEFS["geometry_msgs/msg/PoseStamped"]
    )["geometry_msgs/msg/PoseStamped"]
    header = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "base_link"}
    t = time.perf_counter()
    for _ in range(n):
        v = rng.normal(size=6).tolist()
        twist(
            {
                "header": header,
                "twist": {
                    "linear": dict(zip("xyz", v[:3], strict=True)),
                    "angular": dict(zip("xyz", v[3:], strict=True)),
                },
            }
        )
        pose(
            {
                "header": header,
                "pose": {
                    "position": dict(zip("xyz", v[:3], strict=True)),
                    "orientation": dict(zip("xyzw", v[2:], strict=True)),
                },
            }
        )
    theirs = (time.perf_counter() - t) / n
    return {"twist+pose_us_ours": 1e6 * ours, "twist+pose_us_mcap_ros2": 1e6 * theirs}


def pacer_drift(seconds: float = 5.0, rate_hz: float = 50.0, work_s: float = 2e-4) -> dict:
    """Wall time minus music time after ``seconds`` of ticks doing ``work_s`` of busy work."""
    from dancempc.runtime.pacing import GridPacer, RateLimiterPacer

    out = {}
    n = int(seconds * rate_hz)
    for name, pacer in (
        ("grid", GridPacer(1.0 / rate_hz)),
        ("rate-limiter", RateLimiterPacer(1.0 / rate_hz)),
    ):
        pacer.start()
        t0 = time.perf_counter()
        for _ in range(n):
            end = time.perf_counter() + work_s
            while time.perf_counter() < end:
                pass
            pacer.wait()
        out[f"lag_ms_{name}"] = 1e3 * (time.perf_counter() - t0 - n / rate_hz)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="music time per case [s]")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--json-out", default=None, help="also write the JSON to this file")
    parser.add_argument("--no-served", action="store_true", help="only the pacer and MCAP parts")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        fast = {
            "control.rate_hz": 1000.0, "imu.rate_hz": 1000.0, "plant.rate_hz": 1000.0,
            "estimator.calibration_samples": 200,
        }  # fmt: skip
        cases = [
            ("paper-50Hz-grid", {}, "paper", "grid"),
            ("mpc-50Hz-grid", {}, "mpc", "grid"),
            ("mpc-50Hz-rate-limiter", {}, "mpc", "rate-limiter"),
            ("paper-1kHz-grid", fast, "paper", "grid"),
        ]
        for name, updates, mode, pacer in [] if args.no_served else cases:
            rows.append(served_case(name, updates, mode, pacer, args.duration, tmp))
    cost = mcap_cost()
    drift = pacer_drift()
    result = {"served": rows, "mcap": cost, "pacer_drift": drift, "duration_s": args.duration}
    if args.json_out:
        write_json(args.json_out, result)
    if args.json:
        print(json.dumps(result, indent=2))
        return
    keys = list(rows[0]) if rows else []
    print("  ".join(f"{k:>16}" for k in keys))
    for r in rows:
        print(
            "  ".join(f"{r[k]:>16.4g}" if isinstance(r[k], float) else f"{r[k]:>16}" for k in keys)
        )
    print(
        f"after 5 s at 50 Hz (250 ticks of 0.2 ms work) the loop is behind the music by "
        f"{drift['lag_ms_grid']:.2f} ms (grid pacer) vs {drift['lag_ms_rate-limiter']:.2f} ms "
        "(loop_rate_limiters)"
    )
    print(
        f"MCAP encoding of a TwistStamped + a PoseStamped: {cost['twist+pose_us_ours']:.1f} us "
        f"(this package) vs {cost['twist+pose_us_mcap_ros2']:.1f} us (mcap-ros2-support)"
    )


if __name__ == "__main__":
    main()
