"""How ``experiments/estimators/paper_broad.yaml`` was set: a grid search on the TUNE split only.

Usage::

    .venv/bin/python benchmarks/tune_paper_broad.py [--data DIR]

Split of the public BROAD trials (never tune on what you validate on):

- tune: 02 (slow rotation) and 12 (slow translation);
- check only: 05, 07, 14, 16 (and every BROAD trial not in ``../shared/``).

The paper's filter is per axis, for small tilts: on the rotation trials it fails whatever the
tuning (gimbal lock, wrap-around), so the objective is the inclination RMSE of the tune split's
translation trial (12); 02 is reported, not optimised. To prefer a flat optimum over a sharp one
(what carries over to unseen trials), each grid point is scored by the worst RMSE over itself and
its grid neighbours; the best score wins. The filter's gain depends only on ``q_angle / r_angle``
and ``q_gyro_bias / r_angle`` (scaling all three alike gives the same filter), so ``r_angle`` stays
at the robot's 0.03 and the grid is a factor of ~3 per step in ``q_angle`` and ``q_gyro_bias``
(``euler_rates: true``; see docs/estimation.md for why).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

from dancempc.config import EstimatorConfig
from dancempc.estimate import broad_rmse_deg
from dancempc.estimation import AttitudeEstimator
from dancempc.logs import read_broad_reference, read_log

TUNE = {"02": "02_undisturbed_slow_rotation_B", "12": "12_undisturbed_slow_translation_C"}
OBJECTIVE = ("12",)
Q_ANGLE = [1e-11, 3e-11, 1e-10, 3e-10, 1e-9, 3e-9, 1e-8, 3e-8, 1e-7]
Q_BIAS = [1e-15, 3e-15, 1e-14, 3e-14, 1e-13, 3e-13, 1e-12, 3e-12, 1e-11]
R_ANGLE = [0.03]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--data", default=str(Path(__file__).resolve().parents[2] / "shared/data/imu/broad")
    )
    args = parser.parse_args()
    data = Path(args.data)
    logs = {}
    for key, stem in TUNE.items():
        path = data / f"{stem}.hdf5"
        if not path.is_file():
            sys.exit(f"{path} not found; pass --data DIR")
        ref = read_broad_reference(path)
        logs[key] = (read_log(path), ref, 1.0 / ref.sampling_rate_hz)

    def rmse(key: str, qa: float, qb: float, r: float) -> float:
        log, ref, dt = logs[key]
        cfg = EstimatorConfig(euler_rates=True, q_angle=qa, q_gyro_bias=qb, r_angle=r)
        a = AttitudeEstimator(cfg, dt).estimate(log.t_s, log.gyro_radps, log.acc_mps2)
        return broad_rmse_deg(a[:, 0], a[:, 1], ref.quat_wxyz, ref.movement)["inclination"]

    shape = (len(Q_ANGLE), len(Q_BIAS), len(R_ANGLE))
    grid = np.empty(shape)
    for i, j, k in itertools.product(*map(range, shape)):
        grid[i, j, k] = max(rmse(key, Q_ANGLE[i], Q_BIAS[j], R_ANGLE[k]) for key in OBJECTIVE)
    score = np.empty(shape)
    for i, j, k in itertools.product(*map(range, shape)):
        sl = tuple(slice(max(0, x - 1), x + 2) for x in (i, j, k))
        score[i, j, k] = grid[sl].max()
    i, j, k = np.unravel_index(int(np.argmin(score)), shape)
    qa, qb, r = Q_ANGLE[i], Q_BIAS[j], R_ANGLE[k]
    print(f"best flat optimum: q_angle {qa:g}, q_gyro_bias {qb:g}, r_angle {r:g}")
    print(f"  objective (trial 12) {grid[i, j, k]:.3f} deg, worst neighbour {score[i, j, k]:.3f}")
    print(f"  sharp minimum on the grid: {grid.min():.3f} deg")
    print(f"  trial 02 (reported, not optimised): {rmse('02', qa, qb, r):.2f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
