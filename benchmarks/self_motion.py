"""Self-motion compensation, measured where the truth is known: torso tilt error in simulation.

Usage::

    .venv/bin/python benchmarks/self_motion.py [--scenarios ccl_push strong_push ...] [--json]

For each scenario (default ``ccl_push``, ``strong_push``, ``leading_partner``, ``long_routine``;
the corrector mode the scenario file sets) three closed-loop runs with the IMU model's noise and
bias (the experiment's ``imu`` section):

- ``paper``: the paper's filter with self-motion compensation (the default, as before);
- ``vqf``: VQF 6D with ``estimator.self_motion_compensation: false``;
- ``vqf+comp``: VQF 6D with the base's known body acceleration subtracted from the
  accelerometer first.

Error: the estimator's roll and pitch (``roll_rad``, ``pitch_rad``: the absolute estimate, before
calibration and dead-band) minus the plant's true torso tilt (``roll_true_rad``,
``pitch_true_rad``), as the tilt magnitude error ``hypot(d_roll, d_pitch)``. RMSE [deg] over two
sets of control ticks, taken from the reference so that every variant is scored on the same
ticks: ``motion`` (desired speed > 0.02 m/s) and ``accel`` (desired horizontal acceleration above
0.2 m/s^2: where the accelerometer is disturbed). The runs are closed loop, so a worse estimate
also changes what the robot does (as it would on the robot).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from dancempc import simulate
from dancempc.config import REPO_ROOT, load

SCENARIOS = ["ccl_push", "strong_push", "leading_partner", "long_routine"]
VARIANTS = {
    "paper": {"estimator.kind": "paper"},
    "vqf": {"estimator.kind": "vqf", "estimator.self_motion_compensation": False},
    "vqf+comp": {"estimator.kind": "vqf", "estimator.self_motion_compensation": True},
}
ACCEL_THRESHOLD_MPS2 = 0.2
MOTION_SPEED_MPS = 0.02


def tilt_errors_deg(run: simulate.Run) -> dict[str, float]:
    """RMSE [deg] of the tilt estimate during motion and while the base accelerates."""
    d = run.data
    err = np.hypot(d["roll_rad"] - d["roll_true_rad"], d["pitch_rad"] - d["pitch_true_rad"])
    dt = run.config.dt_s
    # the same ticks for every variant: from the reference (desired) motion, not the closed loop
    vel = np.gradient(np.column_stack([d["x_des_m"], d["y_des_m"]]), dt, axis=0)
    speed = np.hypot(*vel.T)
    accel = np.hypot(*np.gradient(vel, dt, axis=0).T)
    out = {}
    for key, mask in (
        ("motion", speed > MOTION_SPEED_MPS),
        ("accel", accel > ACCEL_THRESHOLD_MPS2),
    ):
        out[key] = float(np.degrees(np.sqrt(np.mean(err[mask] ** 2)))) if mask.any() else np.nan
        out[f"{key}_ticks"] = int(mask.sum())
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=SCENARIOS)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results: dict[str, dict[str, dict[str, float]]] = {}
    for name in args.scenarios:
        base = load(REPO_ROOT / "experiments" / f"{name}.yaml")
        results[name] = {}
        for variant, updates in VARIANTS.items():
            w0 = time.perf_counter()
            run = simulate.run(base.with_updates(updates))
            results[name][variant] = tilt_errors_deg(run)
            print(
                f"{name} {variant}: {results[name][variant]} ({time.perf_counter() - w0:.1f} s)",
                file=sys.stderr,
            )
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print("Torso tilt RMSE [deg], estimate vs the plant's truth (simulation, IMU noise and bias)\n")
    print("| scenario | ticks (motion / accel) | paper | vqf | vqf + compensation | ratio |")
    print("|---|---|---|---|---|---|")
    for name, row in results.items():
        ticks = f"{row['vqf']['motion_ticks']} / {row['vqf']['accel_ticks']}"
        cells = [
            f"{row[v]['motion']:.2f} / {row[v]['accel']:.2f}" for v in ("paper", "vqf", "vqf+comp")
        ]
        ratio = row["vqf+comp"]["accel"] / row["vqf"]["accel"]
        print(f"| {name} | {ticks} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    print(
        "\ncells: during motion / while the reference accelerates (> "
        f"{ACCEL_THRESHOLD_MPS2} m/s^2); ratio: vqf + compensation / vqf while accelerating"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
