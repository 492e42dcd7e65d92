"""The start-up guard's sensing margin: how far the sensed force gets from a hand at rest.

The guard (intent.following.startup_*; dancempc.following.StartupGuard) releases the robot once
the sensed force is ``startup_release_force_n`` away from every force a hand at rest at the
start could make. This runs partners whose hand *is* at rest where the robot starts (behind the
music by more than the measured window) with the release disabled, and prints the largest
distance the sensed force reached from that set over the ticks whose sensed force (0.12 s old)
came from the hand at rest: the release force must stay above it.

    .venv/bin/python benchmarks/startup_margin.py [--workers 2]
"""

from __future__ import annotations

import argparse
import itertools
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STIFFNESS = (50.0, 150.0, 600.0, 1500.0, 2500.0)
DAMPING = (5.0, 40.0, 80.0)
BEHIND_S = (0.4, 0.8)
SCALE = (0.7, 1.3)
MODES = ("mpc", "paper", "paper_feedback")


def one(
    job: tuple[float, float, float, float, str],
) -> tuple[float, float, float, float, str, float]:
    """The largest distance [N] of the sensed force from the at-rest set for one partner."""
    from dancempc import config as cfg
    from dancempc import following, simulate

    stiffness, damping, behind, scale, mode = job
    seen: list[tuple[int, float]] = []
    original = following.StartupGuard.distance_from_rest_n

    def spy(self, force, offset, velocity):  # type: ignore[no-untyped-def]
        value = original(self, force, offset, velocity)
        seen.append((self._tick, value))
        return value

    following.StartupGuard.distance_from_rest_n = spy  # type: ignore[method-assign]
    config = cfg.load(REPO / "experiments" / "partners" / "default.yaml").with_updates(
        {
            "human.leading.stiffness_n_per_m": stiffness,
            "human.leading.damping_ns_per_m": damping,
            "human.leading.time_shift_s": -behind,
            "human.leading.scale": scale,
            "corrector.mode": mode,
            "solver.time_budget_s": 10.0,
            "duration_s": 1.2,
            "intent.following.startup_release_force_n": 1e9,  # never released: measure only
        }
    )
    simulate.run(config)
    delay = int(round(config.intent.following.impedance_delay_s / config.dt_s))
    at_rest = [v for tick, v in seen if (tick - delay) * config.dt_s < behind - 0.02]
    return stiffness, damping, behind, scale, mode, max(at_rest, default=0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    jobs = list(itertools.product(STIFFNESS, DAMPING, BEHIND_S, SCALE, MODES))
    with ProcessPoolExecutor(args.workers) as pool:
        rows = sorted(pool.map(one, jobs), key=lambda r: -r[-1])
    print("| K [N/m] | D [N s/m] | behind [s] | scale | mode | max distance [N] |")
    print("|---|---|---|---|---|---|")
    for k, d, b, s, mode, dist in rows[:10]:
        print(f"| {k:.0f} | {d:.0f} | {b:.1f} | {s:.1f} | {mode} | {dist:.2f} |")
    print(f"\n{len(rows)} partners at rest; largest distance {rows[0][-1]:.2f} N")


if __name__ == "__main__":
    main()
