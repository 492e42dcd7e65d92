"""Random partners nobody tuned on: every mode, one line per run (an audit, not a test).

Each variant takes one of ``experiments/partners/{default,stiff,soft}.yaml`` (in turn) and draws
the partner's stiffness (40-2500 N/m, log-uniform), damping (2-80 N s/m, log-uniform), lead
(-0.4 to +0.5 s), figure scale (0.7-1.35) and the experiment seed from ``--seed``; each variant
runs in paper, paper_feedback and mpc mode, with ``solver.time_budget_s`` 10 s (a loaded
machine's late solve does not change the run). Printed per run: safety stops,
``port_energy_min_j`` (the passivity goal: >= -1 J), force RMS, ``partner_lag_s``, wheel-limit
violation ticks; at the end the runs that miss the goals. Generator seeds looked at while
designing (tune): 7, 101, 102, 31-34, 4242, 9002 and 9102 (after their check); check-only so
far: 9001, 9003, 9101, 9103, 9201-9203, 9401-9403, 9501-9503, 9601-9603, 9701-9702, 9801-9805,
9901-9911 (docs/following.md). Deterministic (no timing); ``--workers`` processes
(:func:`dancempc.campaign.map_local`).

    .venv/bin/python benchmarks/partners_random.py --variants 6 --seed 4242 [--workers 2]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from dancempc.campaign import map_local
from dancempc.modes import MODES

REPO = Path(__file__).resolve().parents[1]
BASES = ("default", "stiff", "soft")
_FIXED = {"solver.time_budget_s": 10.0}
"""A wall-clock budget no solve misses: the runs do not depend on the machine's load."""
KEEP = (
    "safety_stops",
    "port_energy_min_j",
    "force_rms_n",
    "force_peak_n",
    "partner_lag_s",
    "limit_violation_ticks",
)


def variants(n: int, seed: int) -> list[tuple[str, dict[str, Any]]]:
    """``n`` (scenario, overrides) pairs drawn from ``seed``."""
    rng = np.random.default_rng(seed)

    def log_uniform(lo: float, hi: float) -> float:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

    out = []
    for i in range(n):
        overrides = {
            "human.leading.stiffness_n_per_m": log_uniform(40.0, 2500.0),
            "human.leading.damping_ns_per_m": log_uniform(2.0, 80.0),
            "human.leading.time_shift_s": float(rng.uniform(-0.4, 0.5)),
            "human.leading.scale": float(rng.uniform(0.7, 1.35)),
            "seed": int(rng.integers(100, 1000)),
        }
        out.append((BASES[i % len(BASES)], overrides))
    return out


def _run(job: tuple[str, dict[str, Any], str]) -> dict[str, Any]:
    from dancempc import config as cfg
    from dancempc import metrics, simulate

    base, overrides, mode = job
    config = cfg.load(REPO / "experiments" / "partners" / f"{base}.yaml").with_updates(
        {**overrides, **_FIXED, "corrector.mode": mode}
    )
    values = metrics.compute(simulate.run(config))
    return {"scenario": base, "mode": mode, **overrides, **{k: values.get(k) for k in KEEP}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=6)
    parser.add_argument("--seed", type=int, default=4242)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json-out", default=None, help="write every run as JSON here")
    args = parser.parse_args()
    jobs = [((b, o, m),) for b, o in variants(args.variants, args.seed) for m in MODES]
    rows = map_local(_run, jobs, args.workers)  # the campaign's pool (spawned workers)
    for row in rows:
        print(
            f"{row['scenario']:8s} K {row['human.leading.stiffness_n_per_m']:6.0f} "
            f"D {row['human.leading.damping_ns_per_m']:5.1f} "
            f"lead {row['human.leading.time_shift_s']:+.2f} "
            f"scale {row['human.leading.scale']:.2f} seed {row['seed']:3d} {row['mode']:14s} "
            f"stops {row['safety_stops']} port {row['port_energy_min_j']:+.3f} J "
            f"F rms {row['force_rms_n']:.1f} N lag {row['partner_lag_s']} "
            f"limit ticks {row['limit_violation_ticks']}"
        )
    missed = [
        r
        for r in rows
        if r["safety_stops"] or r["port_energy_min_j"] < -1.0 or r["limit_violation_ticks"]
    ]
    print(f"{len(rows)} runs; {len(missed)} with a stop, a wheel-limit violation or port < -1 J")
    for r in missed:
        print("  missed:", r["scenario"], r["mode"], json.dumps({k: r[k] for k in KEEP}))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
