"""Command-line front end of ``dancempc tune`` (the library is :mod:`dancempc.tune`).

This module prints; :mod:`dancempc.tune` only logs and raises.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dancempc.tune import (
    TuneResult,
    TuneSpec,
    load_spec,
    mode_specs,
    prepare,
    raise_interrupted,
    run_tune_modes,
)

__all__ = ["EXIT_WORKER_FAILED", "add_parser", "cmd_tune"]

EXIT_WORKER_FAILED = 3
"""Exit code when a worker failed; the results of the other workers are written all the same."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def add_parser(subparsers: Any) -> None:
    """Register ``dancempc tune``."""
    p = subparsers.add_parser(
        "tune",
        help="tune parameters over a YAML search space (Optuna; resumable, multi-process)",
        description="Run or resume an Optuna study over a YAML search space. Re-running the "
        "same command resumes it; the trial count is the study's total.",
    )
    p.add_argument("spec", help="tuning spec YAML (see docs/tuning.md)")
    p.add_argument("--out", default=None, help="output directory (default runs/tune-<name>)")
    p.add_argument("--workers", type=_positive_int, default=1, help="local worker processes")
    p.add_argument(
        "--storage",
        default=None,
        help="the study storage: a journal file, or an SQLAlchemy URL such as "
        "postgresql://user:pw@host/db for several machines (default: <out>/study.journal)",
    )
    p.add_argument(
        "--trials", type=_positive_int, default=None, help="total trials (overrides n_trials)"
    )
    from dancempc.cli import add_set_option

    add_set_option(
        p,
        "experiments, added to the spec's set: (e.g. --set solver.time_budget_s=10 keeps a busy "
        "machine's load out of the trials; repeatable)",
    )
    p.set_defaults(func=cmd_tune)


@contextlib.contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    previous = signal.signal(signal.SIGTERM, raise_interrupted)
    previous_int = signal.signal(signal.SIGINT, raise_interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)


def _claim_out(spec_path: str, out: str | None) -> Path:
    """The output directory, checked before any trial (issue 15): new, empty, or tune's own."""
    from dancempc import rundir

    path = Path(out) if out is not None else Path("runs") / f"tune-{load_spec(spec_path).name}"
    # (the name does not depend on --set)
    return rundir.claim_output_dir(path, "tune")


def cmd_tune(args: argparse.Namespace) -> int:
    """``dancempc tune SPEC [--out D] [--workers N] [--storage S] [--trials N] [--set K=V]``."""
    from tqdm import tqdm

    bar: dict[str, Any] = {}

    def progress(done: int, total: int) -> None:
        if "bar" not in bar:
            bar["bar"] = tqdm(total=total, initial=done, desc="tune", unit="trial", file=sys.stderr)
        bar["bar"].n = done
        bar["bar"].refresh()

    from dancempc.cli import parse_overrides

    overrides = parse_overrides(args.overrides)
    for _, study_spec in mode_specs(load_spec(args.spec, overrides)):
        prepare(study_spec, args.spec)  # a bad spec or --set fails here, before --out is made
    out = _claim_out(args.spec, args.out)
    try:
        with _sigterm_interrupts():
            results = run_tune_modes(
                args.spec, out, args.workers, args.storage, args.trials, progress, overrides
            )
    except KeyboardInterrupt as error:
        if "bar" in bar:
            bar["bar"].close()
        print(
            "dancempc: tune interrupted; finished trials are kept in the study storage: "
            "run the same command again to resume",
            file=sys.stderr,
        )
        return 143 if "signal 15" in str(error) else 130
    finally:
        if "bar" in bar:
            bar["bar"].close()
    spec = load_spec(args.spec, overrides)
    code = 0
    for mode, result in results.items():
        if mode is not None:
            print(f"\n=== mode {mode} (study {spec.name}.{mode}) ===")
        code = max(code, _report(spec, result))
    if spec.modes is not None:
        print(f"\nevery mode side by side: {out / 'modes.md'}")
    return code


def _report(spec: TuneSpec, result: TuneResult) -> int:
    """Print one study's outcome; return its exit code."""
    from dancempc.cli import format_table

    counts = result.counts
    code = 0
    for failure in result.failures:
        print(f"dancempc: tuning {failure}", file=sys.stderr)
        code = EXIT_WORKER_FAILED
    print(
        f"study: {counts.get('COMPLETE', 0)} complete, {counts.get('PRUNED', 0)} pruned, "
        f"{counts.get('FAIL', 0)} failed (not counted)  storage: {result.storage}"
    )
    if result.best_number is None:
        print("no complete trial")
        return code
    names = spec.objective.names
    values = ", ".join(
        f"{n} = {v:.6g}" for n, v in zip(names, result.best_values or [], strict=True)
    )
    base = ", ".join(
        f"{n} = {v:.6g}" for n, v in zip(names, result.base_values or [], strict=False)
    )
    print(
        f"best trial {result.best_number}: {values}  (default: {base or 'not evaluated'})"
        + ("" if result.feasible else "  [infeasible]")
    )
    for key, value in result.best_params.items():
        print(f"  {key}: {value!r}")
    for name in result.base_metrics:
        problem_keys = spec.objective.metrics + [c.metric for c in spec.constraints]
        keys = list(
            dict.fromkeys(problem_keys + ["track_rms_m", "force_rms_n", "limit_violation_ticks"])
        )
        print(f"\n{name}")
        print(
            format_table(
                {"default": result.base_metrics[name], "tuned": result.best_metrics.get(name, {})},
                keys,
            )
        )
    for note in result.notes:
        print(f"note: {note}")
    print(f"\noutput: {result.out_dir}")
    for path in result.best_yaml.values():
        print(f"best experiment: {path}  (dancempc run {path})")
    if code:
        print(
            f"dancempc: {len(result.failures)} tuning worker(s) failed (see above)", file=sys.stderr
        )
    return code
