"""Inclination accuracy and speed of the estimators on the BROAD recordings.

Usage::

    .venv/bin/python benchmarks/estimate_broad.py [--data DIR] [--json] [--no-ahrs] [--repeat 5]

For each trial (02, 05, 07 rotation; 12, 14 translation): BROAD's inclination RMSE over the
movement samples (``dancempc.estimate.broad_rmse_deg``) of the paper's per-axis Kalman filter
(tuned for BROAD, see ``PAPER_BROAD``; and with the robot's default tuning), the robust estimator
(defaults), and the ``ahrs`` package's Madgwick, Mahony and EKF in 6D mode (defaults, frequency =
the trial's rate). Speed: samples per second in batch mode, median of ``--repeat`` runs (wall
clock and CPU time); ahrs once. Also checks that streaming the robust estimator sample by sample
gives the batch result, and times ``dancempc estimate`` end to end on trial 12.

BROAD: D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A Benchmark for Robust Inertial
Orientation Estimation", Data 6(7):72, 2021, CC BY 4.0, https://github.com/dlaidig/broad.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dancempc.config import EstimatorConfig
from dancempc.estimate import broad_rmse_deg, run_estimate
from dancempc.estimation import AttitudeEstimator
from dancempc.logs import read_broad_reference, read_log
from dancempc.robust import RobustEstimator
from dancempc.types import ImuSample

TRIALS = {
    "02": "02_undisturbed_slow_rotation_B",
    "05": "05_undisturbed_slow_rotation_with_breaks_B",
    "07": "07_undisturbed_fast_rotation_B",
    "12": "12_undisturbed_slow_translation_C",
    "14": "14_undisturbed_slow_translation_with_breaks_B",
}
PAPER_BROAD = {"euler_rates": True, "q_angle": 3e-10, "q_gyro_bias": 3e-12, "r_angle": 1e-3}


def find_data(explicit: str | None) -> Path:
    here = Path(__file__).resolve()
    candidates = [Path(explicit)] if explicit else []
    if os.environ.get("DANCEMPC_SHARED_DATA"):
        candidates.append(Path(os.environ["DANCEMPC_SHARED_DATA"]) / "imu/broad")
    candidates += [here.parents[2] / "shared/data/imu/broad"]
    for candidate in candidates:
        if (candidate / f"{TRIALS['12']}.hdf5").is_file():
            return candidate
    sys.exit(f"BROAD data not found in {[str(c) for c in candidates]}; pass --data DIR")


def timed(fn, repeat: int) -> tuple[np.ndarray, float, float]:
    """Run fn() repeat times; return its last result, median wall and median CPU time [s]."""
    walls, cpus = [], []
    result = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return result, float(np.median(walls)), float(np.median(cpus))


def euler_from_wxyz(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    roll = np.arctan2(
        2 * (q[:, 0] * q[:, 1] + q[:, 2] * q[:, 3]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    )
    pitch = np.arcsin(np.clip(2 * (q[:, 0] * q[:, 2] - q[:, 3] * q[:, 1]), -1.0, 1.0))
    return roll, pitch


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default=None, help="folder with the BROAD .hdf5 files")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--no-ahrs", action="store_true", help="skip ahrs (slow: ~3 min)")
    parser.add_argument("--repeat", type=int, default=5, help="timing repeats (median)")
    args = parser.parse_args()
    data = find_data(args.data)
    estimators = {
        "paper": lambda dt: AttitudeEstimator(EstimatorConfig(**PAPER_BROAD), dt),
        "paper_robot_defaults": lambda dt: AttitudeEstimator(EstimatorConfig(), dt),
        "robust": lambda dt: RobustEstimator(EstimatorConfig(), dt),
    }
    ahrs = None
    if not args.no_ahrs:
        try:
            import ahrs  # type: ignore[no-redef]
        except ImportError:
            print("ahrs not installed (pip install -e '.[test]'); skipping it", file=sys.stderr)
    results: dict[str, dict[str, dict[str, float]]] = {}
    for name, stem in TRIALS.items():
        path = data / f"{stem}.hdf5"
        log = read_log(path)
        ref = read_broad_reference(path)
        dt = 1.0 / ref.sampling_rate_hz
        n = len(log)
        row: dict[str, dict[str, float]] = {}
        for key, make in estimators.items():
            repeat = args.repeat if key != "paper_robot_defaults" else 1

            def run(make=make, dt=dt, log=log):  # noqa: ANN202
                return make(dt).estimate(log.t_s, log.gyro_radps, log.acc_mps2)

            angles, wall, cpu = timed(run, repeat)
            rmse = broad_rmse_deg(angles[:, 0], angles[:, 1], ref.quat_wxyz, ref.movement)
            row[key] = {
                "inclination_rmse_deg": rmse["inclination"],
                "samples_per_s": n / wall,
                "samples_per_s_cpu": n / cpu,
            }
        if ahrs is not None:
            for key, cls in (
                ("ahrs_madgwick", ahrs.filters.Madgwick),
                ("ahrs_mahony", ahrs.filters.Mahony),
                ("ahrs_ekf", ahrs.filters.EKF),
            ):
                q, wall, cpu = timed(
                    lambda cls=cls, log=log, rate=ref.sampling_rate_hz: (
                        cls(gyr=log.gyro_radps, acc=log.acc_mps2, frequency=rate).Q
                    ),
                    1,
                )
                roll, pitch = euler_from_wxyz(q)
                rmse = broad_rmse_deg(roll, pitch, ref.quat_wxyz, ref.movement)
                row[key] = {
                    "inclination_rmse_deg": rmse["inclination"],
                    "samples_per_s": n / wall,
                    "samples_per_s_cpu": n / cpu,
                }
        results[name] = row
        if not args.json:
            print(
                f"trial {name}: "
                + ", ".join(f"{k} {v['inclination_rmse_deg']:.3f}" for k, v in row.items()),
                file=sys.stderr,
            )
    # streaming == batch, and the end-to-end command, on trial 12
    path = data / f"{TRIALS['12']}.hdf5"
    log = read_log(path)
    dt = 1.0 / read_broad_reference(path).sampling_rate_hz
    batch = RobustEstimator(EstimatorConfig(), dt).estimate(log.t_s, log.gyro_radps, log.acc_mps2)
    stream_est = RobustEstimator(EstimatorConfig(), dt)
    w0 = time.perf_counter()
    stream = np.array(
        [
            stream_est.update(ImuSample(log.t_s[k], log.gyro_radps[k], log.acc_mps2[k]))
            for k in range(len(log))
        ]
    )
    stream_s = time.perf_counter() - w0
    with tempfile.TemporaryDirectory() as tmp:
        e2e = {}
        for kind in ("paper", "robust"):
            res = run_estimate(path, kind, out_path=Path(tmp) / f"{kind}.csv")
            e2e[kind] = {"total_s": res.total_s, "estimator_samples_per_s": res.samples_per_s}
    summary = {
        "trials": results,
        "stream_vs_batch_max_abs_rad": float(np.max(np.abs(stream - batch))),
        "stream_us_per_sample": 1e6 * stream_s / len(log),
        "estimate_command_trial_12": e2e,
        "machine": f"{platform.machine()}, python {platform.python_version()}",
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print_table(summary)
    return 0


def print_table(summary: dict) -> None:
    trials = summary["trials"]
    keys = list(next(iter(trials.values())))
    print("Inclination RMSE over movement samples [deg] (BROAD definition)\n")
    print("| estimator | " + " | ".join(trials) + " | samples/s (trial 12, median) |")
    print("|---" * (len(trials) + 2) + "|")
    for key in keys:
        cells = [f"{trials[t][key]['inclination_rmse_deg']:.2f}" for t in trials]
        speed = trials["12"][key]["samples_per_s"]
        cpu = trials["12"][key]["samples_per_s_cpu"]
        print(f"| {key} | " + " | ".join(cells) + f" | {speed:,.0f} (CPU {cpu:,.0f}) |")
    print()
    diff = summary["stream_vs_batch_max_abs_rad"]
    print(
        f"robust streamed vs batch, trial 12: max |diff| {diff:.1e} rad,"
        f" {summary['stream_us_per_sample']:.0f} us/sample streamed"
    )
    for kind, v in summary["estimate_command_trial_12"].items():
        print(
            f"dancempc estimate trial 12 --estimator {kind}: {v['total_s']:.2f} s end to end, "
            f"estimator {v['estimator_samples_per_s']:,.0f} samples/s"
        )
    print(f"machine: {summary['machine']}")


if __name__ == "__main__":
    sys.exit(main())
