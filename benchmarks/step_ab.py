"""``MpcCorrector.step()`` of several evaluation paths on the same ticks, interleaved (A/B).

This machine's speed drifts by up to 2x within minutes, so two separate runs cannot compare two
ways of running the same tick. Here the variants (``tick_map/daqp_call[/option...]``, e.g.
``numpy/python``: the NumPy tick map and ``daqp.Model``; ``compiled/native``: the compiled tick
map and DAQP's C API; options ``map``: the form's affine map inside the compiled tick map, as
before session 12, instead of ``dancempc.correctors.affine``; ``shift`` / ``noshift``:
``solver.daqp_shift`` on / off instead of auto) are built
side by side and every tick steps each of them on the same input, in turn; the closed loop
follows the first one. Timed: the thread's CPU time of each step (preemption is not in it).
``cmd_max_diff`` is the largest difference of a variant's command to the first's [m/s, rad/s]
(they solve the same QP; the paths round differently in the last bits).

    .venv/bin/python benchmarks/step_ab.py                       # daqp, N = 25, the table
    .venv/bin/python benchmarks/step_ab.py --horizon 100 --json-out FILE
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any
from unittest import mock

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _out import write_json  # noqa: E402
from mpc_step import circle_reference  # noqa: E402

from dancempc.config import DriveConfig, MpcConfig, SolverConfig  # noqa: E402
from dancempc.correctors.base import CorrectorInput  # noqa: E402
from dancempc.correctors.mpc import MpcCorrector  # noqa: E402
from dancempc.correctors.tickmap import TickMap  # noqa: E402
from dancempc.robot.drive import Drive  # noqa: E402

DEFAULT_VARIANTS = "numpy/python,compiled/python,compiled/native"


def measure(
    variants: list[str], backend: str, horizon: int, ticks: int, dt: float = 0.02
) -> dict[str, Any]:
    """Per variant: thread CPU medians/p99 of ``step()`` [us] and the command difference."""
    ref = circle_reference(ticks * dt + 5.0)
    drive = Drive(DriveConfig())
    correctors = []
    for variant in variants:
        tick_map, _, call = variant.partition("/")
        call, *options = call.split("/")
        shift = "on" if "shift" in options else "off" if "noshift" in options else "auto"
        solver = SolverConfig(
            daqp_shift=shift,  # type: ignore[arg-type]
            backend=backend,  # type: ignore[arg-type]
            time_budget_s=1.0,
            tick_map=tick_map,  # type: ignore[arg-type]
            daqp_call=call or "auto",  # type: ignore[arg-type]
        )
        # ``.../map``: the form's affine map inside the compiled tick map (TickMap.affine_in_c)
        with mock.patch.object(TickMap, "affine_in_c", "map" not in options):
            correctors.append(MpcCorrector(MpcConfig(horizon=horizon), solver, ref, drive, dt))
    pose, vel = np.zeros(3), np.zeros(3)
    for c in correctors:
        c.reset(pose)
    gain = -math.expm1(-dt / 0.03)
    cpu_ns: list[list[int]] = [[] for _ in variants]
    diff = [0.0 for _ in variants]
    for k in range(ticks):
        t = k * dt
        push = 1.0 <= t < 2.5
        inp = CorrectorInput(
            t_s=t,
            pose=pose.copy(),
            velocity=vel.copy(),
            q_human=np.array([0.5, 0.3, 0.4]) if push else np.zeros(3),
            human_active=np.array([push, push, push]),
        )
        order = range(len(correctors)) if k % 2 == 0 else reversed(range(len(correctors)))
        outs: dict[int, Any] = {}
        for i in order:  # alternate the order: neither variant always runs on a warm cache
            c0 = time.thread_time_ns()
            outs[i] = correctors[i].step(inp)
            cpu_ns[i].append(time.thread_time_ns() - c0)
        first = outs[0]
        for i in range(len(correctors)):
            diff[i] = max(diff[i], float(np.max(np.abs(outs[i].cmd - first.cmd))))
        vel = vel + gain * (first.cmd - vel)
        pose = pose + dt * vel
    result: dict[str, Any] = {"backend": backend, "horizon": horizon, "ticks": ticks}
    for i, variant in enumerate(variants):
        c = correctors[i]
        cpu = np.asarray(cpu_ns[i]) * 1e-3
        result[variant] = {
            "cpu_median_us": float(np.median(cpu)),
            "cpu_p99_us": float(np.percentile(cpu, 99)),
            "cmd_max_diff": diff[i],
            "tick_map": "numpy" if c._tick_map is None else c._tick_map.mode,
            "daqp_call": getattr(c.backend, "call", ""),
            "fallbacks": int(c.n_fallbacks),
        }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default=DEFAULT_VARIANTS, help="tick_map/daqp_call, ...")
    parser.add_argument("--backend", default="daqp")
    parser.add_argument("--horizon", type=int, default=25)
    parser.add_argument("--ticks", type=int, default=1500)
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--json-out", default=None, help="also write the JSON to this file")
    args = parser.parse_args()
    res = measure(args.variants.split(","), args.backend, args.horizon, args.ticks)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{args.backend}, N = {args.horizon}, {args.ticks} ticks, interleaved:")
        for variant in args.variants.split(","):
            r = res[variant]
            print(
                f"  {variant:18s} [{r['tick_map']}, {r['daqp_call'] or '-'}]"
                f" step CPU median {r['cpu_median_us']:7.1f} us, p99 {r['cpu_p99_us']:7.1f} us,"
                f" |cmd - first| <= {r['cmd_max_diff']:.1e}, fallbacks {r['fallbacks']}"
            )
    if args.json_out:
        write_json(args.json_out, res)


if __name__ == "__main__":
    main()
