"""Inclination accuracy and speed of the estimators on the public BROAD recordings.

Usage::

    .venv/bin/python benchmarks/estimate_broad.py [--data DIR] [--json] [--no-ahrs] [--repeat 7]

For every public trial (02, 05, 07 rotation; 12, 14 slow and 16 fast translation): BROAD's
inclination RMSE over the movement samples with ground truth (``dancempc.estimate.broad_rmse_deg``)
of

- ``vqf``: ``estimator.kind: vqf`` (VQF 6D, the vqf package's defaults) through dancempc;
- ``paper_broad``: the paper's per-axis Kalman filter with
  ``experiments/estimators/paper_broad.yaml`` (set on the tune split 02 + 12 only, by
  ``benchmarks/tune_paper_broad.py``);
- ``paper_robot``: the paper's filter with the robot's defaults;
- ``ahrs_*``: the ahrs package's Madgwick, Mahony and EKF in 6D mode (defaults, frequency = the
  trial's rate).

Split: tune = 02, 12; check only = 05, 07, 14, 16 (VQF is not tuned at all).

Speed: samples per second in batch mode on trial 16 (and 12), median and 10th/90th percentile of
``--repeat`` runs, wall clock and CPU time (``time.process_time``); the machine's load (``uptime``)
is printed with them: on a shared machine the wall-clock numbers drop under load. ahrs once.

BROAD: D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A Benchmark for Robust Inertial
Orientation Estimation", Data 6(7):72, 2021, CC BY 4.0, https://github.com/dlaidig/broad.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import vqf

from dancempc.config import EstimatorConfig
from dancempc.estimate import broad_rmse_deg, load_estimator_config, run_estimate
from dancempc.estimation import AttitudeEstimator
from dancempc.logs import read_broad_reference, read_log
from dancempc.vqf_estimator import VqfEstimator, euler_from_quaternion

TRIALS = {
    "02": "02_undisturbed_slow_rotation_B",
    "05": "05_undisturbed_slow_rotation_with_breaks_B",
    "07": "07_undisturbed_fast_rotation_B",
    "12": "12_undisturbed_slow_translation_C",
    "14": "14_undisturbed_slow_translation_with_breaks_B",
    "16": "16_undisturbed_fast_translation_B",
}
TUNE = ("02", "12")
SPEED_TRIALS = ("16", "12")
PRESET = Path(__file__).resolve().parents[1] / "experiments/estimators/paper_broad.yaml"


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


def timed(fn, repeat: int) -> tuple[object, dict[str, float]]:
    """Run fn() repeat times; its last result and wall/CPU median, p10, p90 [s]."""
    walls, cpus = [], []
    result = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    stats = {}
    for key, values in (("wall", walls), ("cpu", cpus)):
        stats[f"{key}_median_s"] = float(np.median(values))
        stats[f"{key}_p10_s"] = float(np.percentile(values, 10))
        stats[f"{key}_p90_s"] = float(np.percentile(values, 90))
    return result, stats


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "uptime unavailable"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default=None, help="folder with the BROAD .hdf5 files")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--no-ahrs", action="store_true", help="skip ahrs (slow: ~3 min)")
    parser.add_argument("--repeat", type=int, default=7, help="timing repeats (median)")
    args = parser.parse_args()
    data = find_data(args.data)
    preset = load_estimator_config(PRESET)
    estimators = {
        "vqf": lambda dt: VqfEstimator(EstimatorConfig(), dt),
        "paper_broad": lambda dt: AttitudeEstimator(preset, dt),
        "paper_robot": lambda dt: AttitudeEstimator(EstimatorConfig(), dt),
    }
    ahrs = None
    if not args.no_ahrs:
        try:
            import ahrs  # type: ignore[no-redef]
        except ImportError:
            print("ahrs not installed (pip install -e '.[test]'); skipping it", file=sys.stderr)
    load_before = uptime()
    results: dict[str, dict[str, dict[str, float]]] = {}
    speed: dict[str, dict[str, dict[str, float]]] = {}
    for name, stem in TRIALS.items():
        path = data / f"{stem}.hdf5"
        log = read_log(path)
        ref = read_broad_reference(path)
        dt = 1.0 / ref.sampling_rate_hz
        n = len(log)
        row: dict[str, dict[str, float]] = {}
        for key, make in estimators.items():
            repeat = args.repeat if name in SPEED_TRIALS else 1

            def run(make=make, dt=dt, log=log):  # noqa: ANN202
                return make(dt).estimate(log.t_s, log.gyro_radps, log.acc_mps2)

            angles, stats = timed(run, repeat)
            rmse = broad_rmse_deg(angles[:, 0], angles[:, 1], ref.quat_wxyz, ref.movement)
            row[key] = {"inclination_rmse_deg": rmse["inclination"]}
            if name in SPEED_TRIALS:
                speed.setdefault(name, {})[key] = {
                    "samples": n,
                    "samples_per_s_wall": n / stats["wall_median_s"],
                    "samples_per_s_wall_p10": n / stats["wall_p90_s"],
                    "samples_per_s_wall_p90": n / stats["wall_p10_s"],
                    "samples_per_s_cpu": n / stats["cpu_median_s"],
                }
        if name in SPEED_TRIALS:
            g = np.ascontiguousarray(log.gyro_radps)
            a = np.ascontiguousarray(log.acc_mps2)
            _, stats = timed(lambda g=g, a=a, dt=dt: vqf.VQF(dt).updateBatch(g, a), args.repeat)
            speed[name]["vqf_package_direct"] = {
                "samples": n,
                "samples_per_s_wall": n / stats["wall_median_s"],
                "samples_per_s_wall_p10": n / stats["wall_p90_s"],
                "samples_per_s_wall_p90": n / stats["wall_p10_s"],
                "samples_per_s_cpu": n / stats["cpu_median_s"],
            }
        if ahrs is not None:
            for key, cls in (
                ("ahrs_madgwick", ahrs.filters.Madgwick),
                ("ahrs_mahony", ahrs.filters.Mahony),
                ("ahrs_ekf", ahrs.filters.EKF),
            ):
                q = cls(gyr=log.gyro_radps, acc=log.acc_mps2, frequency=ref.sampling_rate_hz).Q
                roll, pitch, _ = euler_from_quaternion(q)
                rmse = broad_rmse_deg(roll, pitch, ref.quat_wxyz, ref.movement)
                row[key] = {"inclination_rmse_deg": rmse["inclination"]}
        results[name] = row
        if not args.json:
            print(
                f"trial {name}: "
                + ", ".join(f"{k} {v['inclination_rmse_deg']:.3f}" for k, v in row.items()),
                file=sys.stderr,
            )
    # the end-to-end command on trial 16
    path = data / f"{TRIALS['16']}.hdf5"
    with tempfile.TemporaryDirectory() as tmp:
        e2e = {}
        for kind in ("vqf", "paper"):
            res = run_estimate(path, kind, out_path=Path(tmp) / f"{kind}.csv")  # type: ignore[arg-type]
            e2e[kind] = {"total_s": res.total_s, "estimator_samples_per_s": res.samples_per_s}
    summary = {
        "trials": results,
        "tune_split": list(TUNE),
        "speed": speed,
        "estimate_command_trial_16": e2e,
        "machine": f"{platform.machine()}, python {platform.python_version()}",
        "uptime_before": load_before,
        "uptime_after": uptime(),
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print_table(summary)
    return 0


def print_table(summary: dict) -> None:
    trials = summary["trials"]
    keys = list(next(iter(trials.values())))
    tune = set(summary["tune_split"])
    names = [f"{t} (tune)" if t in tune else t for t in trials]
    print("Inclination RMSE over movement samples [deg] (BROAD definition)\n")
    print("| estimator | " + " | ".join(names) + " |")
    print("|---" * (len(trials) + 1) + "|")
    for key in keys:
        cells = [f"{trials[t][key]['inclination_rmse_deg']:.2f}" for t in trials]
        print(f"| {key} | " + " | ".join(cells) + " |")
    print("\nBatch throughput [samples/s]: wall median (p10-p90), CPU median\n")
    for trial, rows in summary["speed"].items():
        for key, v in rows.items():
            print(
                f"trial {trial} ({v['samples']} samples) {key}: {v['samples_per_s_wall']:,.0f} "
                f"({v['samples_per_s_wall_p10']:,.0f}-{v['samples_per_s_wall_p90']:,.0f}), "
                f"CPU {v['samples_per_s_cpu']:,.0f}"
            )
    for kind, v in summary["estimate_command_trial_16"].items():
        print(
            f"dancempc estimate trial 16 --estimator {kind}: {v['total_s']:.2f} s end to end, "
            f"estimator {v['estimator_samples_per_s']:,.0f} samples/s"
        )
    print(f"machine: {summary['machine']}")
    print(f"load before: {summary['uptime_before']}")
    print(f"load after:  {summary['uptime_after']}")


if __name__ == "__main__":
    sys.exit(main())
