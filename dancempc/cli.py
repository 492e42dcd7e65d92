"""Command line: ``dancempc run | compare | tune | estimate | plot``.

Exit codes: 0 success, 2 bad input (config, path, arguments), 1 an unexpected failure.
Only this module prints.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dancempc.errors import DanceMpcError
from dancempc.modes import MODES

if TYPE_CHECKING:
    from dancempc.figure_process import FigureProcess

__all__ = ["main"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def _summary_keys() -> tuple[str, ...]:
    """The rows of the comparison table: the run's outcome, then the registry's summary metrics."""
    from dancempc.metrics import SUMMARY_NAMES

    return ("outcome", *SUMMARY_NAMES)


def _fail(message: str) -> int:
    print(f"dancempc: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


_QUIET = False
"""Set by ``-q``: no progress bars."""


def _progress_bar(
    desc: str, unit: str = "tick"
) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    bar: dict[str, Any] = {}

    def update(done: int, total: int) -> None:
        if _QUIET:
            return
        if "bar" not in bar:
            from tqdm import tqdm

            # No monitor thread: compare forks worker processes after its bar has started.
            tqdm.monitor_interval = 0
            bar["bar"] = tqdm(
                total=total, desc=desc, unit=unit, leave=False, file=sys.stderr,
                # No bar when stderr is not a terminal (logs, make demo > file), unless
                # DANCEMPC_PROGRESS=1 asks for one anyway.
                disable=False if os.environ.get("DANCEMPC_PROGRESS") == "1" else None,
            )  # fmt: skip
        bar["bar"].update(done - bar["bar"].n)

    def close() -> None:
        if "bar" in bar:
            bar["bar"].close()

    return update, close


def _format_value(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, dict) and "short" in value:  # an outcome (dancempc.outcome)
        return str(value["short"])
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def format_table(columns: dict[str, dict[str, Any]], keys: Sequence[str] | None = None) -> str:
    """An aligned text table: one row per metric with its unit, one column per mode.

    ``keys`` default to the registry's comparison metrics (``metrics.SUMMARY_NAMES``); a value
    that is not defined for the run (``None``, e.g. ``partner_lag_s`` without a leading partner)
    shows as ``-``.
    """
    from dancempc.metrics import METRICS

    keys = _summary_keys() if keys is None else tuple(keys)
    units = {m.name: m.unit for m in METRICS}
    names = list(columns)
    width = max(len(k) for k in keys)
    unit_w = max(len("unit"), *(len(units.get(k, "")) for k in keys))
    cells = {n: [_format_value(columns[n].get(k)) for k in keys] for n in names}
    col_w = {n: max(len(n), *(len(c) for c in cells[n])) for n in names}
    lines = [
        "metric".ljust(width)
        + "  "
        + "unit".ljust(unit_w)
        + "  "
        + "  ".join(n.rjust(col_w[n]) for n in names)
    ]
    lines.append("-" * len(lines[0]))
    for i, key in enumerate(keys):
        lines.append(
            key.ljust(width)
            + "  "
            + units.get(key, "").ljust(unit_w)
            + "  "
            + "  ".join(cells[n][i].rjust(col_w[n]) for n in names)
        )
    return "\n".join(lines)


SET_COMMANDS = ("run", "compare", "serve", "sim-robot")
"""Subcommands that load an experiment and so take ``--set`` (added if they lack it)."""
_OVERRIDES: list[str] = []
"""``--set`` items of the current command (for subcommands registered by other modules)."""


def add_set_option(parser: argparse.ArgumentParser, what: str | None = None) -> None:
    """Add ``--set dotted.key=value`` (repeatable) to a subcommand."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override one key of the {what}"
        if what
        else "override one config key, e.g. --set corrector.mpc.horizon=30 or "
        "--set safety.yaw_rate_limit_radps='90 deg/s' (the value is read as YAML and validated "
        "like the file; config.yaml records the result; repeatable)",
    )


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}``, each value read as YAML.

    Raises
    ------
    ConfigError
        If an item has no ``=``, an empty key, or a value that is not valid YAML.
    """
    import yaml

    from dancempc.errors import ConfigError

    updates: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError([("--set", item, "KEY=VALUE with a dotted key, e.g. seed=3")])
        try:
            updates[key] = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as error:
            raise ConfigError([(key, text, f"a YAML value: {error}")]) from None
    return updates


def _load_config(
    path: str, mode: str | None, seed: int | None, overrides: Sequence[str] | None = None
) -> Any:
    """Load an experiment with ``--set`` items (default: the current command's), mode and seed."""
    from dancempc import config as cfg

    experiment = cfg.load(path)
    updates = parse_overrides(_OVERRIDES if overrides is None else overrides)
    if mode is not None:
        updates["corrector.mode"] = mode
    if seed is not None:
        updates["seed"] = seed
    return experiment.with_updates(updates) if updates else experiment


def run_one(experiment: Any, out_dir: Path, progress_desc: str | None = None) -> dict[str, Any]:
    """Simulate one experiment and write its run directory; return its summary (metrics.json)."""
    from dancempc import metrics, plots, rundir, simulate
    from dancempc.config import dump

    update, close = _progress_bar(progress_desc or experiment.name)
    try:
        result = simulate.run(experiment, progress=update)
    finally:
        close()
    values = metrics.compute(result)
    config_text = dump(result.config)  # once, for metrics.json and config.yaml
    run_summary = rundir.summary(result, values, config_text)
    rundir.write_run(
        result, values, out_dir, figures=plots.run_figures, run_summary=run_summary,
        config_text=config_text,
    )  # fmt: skip
    return run_summary


def _outcome_lines(columns: dict[str, dict[str, Any]]) -> list[str]:
    """One line per run that did not end well (stopped, degraded, fallbacks)."""
    lines = []
    for name, values in columns.items():
        outcome = values.get("outcome") or {}
        if outcome.get("status", "ok") != "ok":
            lines.append(f"{name}: {outcome.get('summary')}")
    return lines


def _print_table(columns: dict[str, dict[str, Any]]) -> None:
    print(format_table(columns))
    for line in _outcome_lines(columns):
        print(f"note: {line}")


def cmd_run(args: argparse.Namespace) -> int:
    """``dancempc run EXPERIMENT.yaml [--mode paper|mpc] [--out DIR] [--seed N]``."""
    from dancempc.lazy_imports import defer_numpy_extras

    defer_numpy_extras()  # before SciPy: NumPy's f2py and testing stay unloaded (~60 ms)
    from dancempc import rundir

    experiment = _load_config(args.experiment, args.mode, args.seed, args.overrides)
    out = (
        Path(args.out)
        if args.out
        else rundir.default_run_dir(experiment.name, experiment.corrector.mode)
    )
    rundir.check_output_dir(out)  # before simulating: a refused --out loses nothing (issue 15)
    values = run_one(experiment, out, f"{experiment.name} [{experiment.corrector.mode}]")
    _print_table({experiment.corrector.mode: values})
    print(f"\nrun directory: {out}")
    return EXIT_OK


MAX_CAMPAIGN_SEEDS = 100_000
"""Most seeds one campaign runs (``--seeds``, ``--seed-list``): at ~1 s a seed, over a day."""


def _seed_list(args: argparse.Namespace) -> list[int] | None:
    """The campaign's seeds from ``--seeds N`` / ``--seed-list``, or None for one compare."""
    if args.seeds is not None and args.seed_list is not None:
        raise _BadArgumentsError("give --seeds N or --seed-list, not both")
    if args.workers is not None and args.workers < 1:
        raise _BadArgumentsError(f"--workers must be >= 1, got {args.workers}")
    if args.seeds is None and args.seed_list is None:
        if args.scheduler is not None:
            raise _BadArgumentsError("--scheduler needs --seeds N or --seed-list")
        return None
    if args.seed is not None:
        raise _BadArgumentsError(
            "--seed is for one comparison; with --seeds/--seed-list leave it out"
        )
    if args.workers is not None and args.scheduler is not None:
        raise _BadArgumentsError("give --workers K (local processes) or --scheduler URL, not both")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise _BadArgumentsError(
            f"--scheduler must be tcp://HOST:PORT or tls://HOST:PORT, got {args.scheduler!r}"
        )
    if args.seeds is not None:
        if not 1 <= args.seeds <= MAX_CAMPAIGN_SEEDS:
            raise _BadArgumentsError(
                f"--seeds must be 1 to {MAX_CAMPAIGN_SEEDS:,}, got {args.seeds}"
            )
        return list(range(args.seeds))
    try:
        seeds = [int(part) for part in args.seed_list.split(",") if part.strip()]
    except ValueError:
        raise _BadArgumentsError(
            f"--seed-list must be comma-separated integers >= 0, got {args.seed_list!r}"
        ) from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise _BadArgumentsError(
            f"--seed-list must be distinct comma-separated integers >= 0, got {args.seed_list!r}"
        )
    if len(seeds) > MAX_CAMPAIGN_SEEDS:
        raise _BadArgumentsError(
            f"--seed-list must have at most {MAX_CAMPAIGN_SEEDS:,} seeds, got {len(seeds):,}"
        )
    return seeds


class _BadArgumentsError(DanceMpcError):
    """Command-line arguments that do not fit together (exit 2)."""


def cmd_campaign(args: argparse.Namespace, seeds: list[int]) -> int:
    """``dancempc compare EXPERIMENT.yaml --seeds N``: both modes on many seeds, paired stats."""
    from tqdm import tqdm

    from dancempc import campaign, rundir
    from dancempc import config as cfg

    base = _load_config(args.experiment, None, None, args.overrides)
    out = rundir.check_output_dir(
        Path(args.out) if args.out else rundir.default_run_dir(base.name, "campaign")
    )
    bar = tqdm(
        total=len(args.modes) * len(seeds),
        desc=f"{base.name} seeds x modes",
        unit="run",
        file=sys.stderr,
    )

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    try:
        result = campaign.run_campaign(
            base,
            seeds,
            modes=args.modes,
            workers=args.workers or 1,
            scheduler=args.scheduler,
            progress=progress,
        )
    finally:
        bar.close()
    stats = campaign.statistics(result)
    table = campaign.format_statistics(stats, result.modes, _summary_keys())
    failed = result.failed
    with rundir.atomic_directory(out) as tmp:
        (tmp / "config.yaml").write_text(cfg.dump(base))
        campaign.write_per_seed(result, tmp / "per_seed.csv")
        payload: dict[str, Any] = dict(stats)
        payload["_campaign"] = {
            "experiment": base.name,
            "seeds": list(result.seeds),
            "modes": list(result.modes),
            "paired_seeds": result.paired_seeds(),
            "failed": [{"seed": r.seed, "mode": r.mode, "error": r.error} for r in failed],
            "engine": args.scheduler or f"{args.workers or 1} local worker(s)",
        }
        rundir.write_json(tmp / "statistics.json", payload)
        (tmp / "table.txt").write_text(table + "\n")
        campaign.statistics_figure(result, stats).savefig(tmp / "statistics.png", dpi=110)
    print(table)
    if failed:
        names = ", ".join(f"{r.seed} [{r.mode}]" for r in failed)
        print(f"\n{len(failed)} of {len(result.results)} runs failed: {names}", file=sys.stderr)
    print(f"\ncampaign directory: {out} (per_seed.csv, statistics.json, table.txt, statistics.png)")
    return EXIT_OK if len(failed) < len(result.results) else EXIT_FAILURE


def _mode_cost(mode: str) -> float:
    """Rough simulation cost of a mode, for starting the costliest first (the MPC's build)."""
    from dancempc.modes import reads

    return 2.0 if reads(mode, "corrector.mpc.horizon") else 1.0


def _compare_workers(runs: int, cores: int) -> int:
    """Default worker processes of one comparison: one per run when there are cores to share.

    The runs take unequal times (the MPC's about twice the paper mode's, and three modes on two
    cores): with fewer workers than runs the last run starts when a worker frees up and runs on
    alone while the other cores idle. One process per run lets the system share the cores
    between all of them until each ends (the total CPU time is the same); on one core they run
    in this process, one after the other.
    """
    return runs if cores > 1 else 1


def _compare_mode(
    experiment: Any, out_dir: Path, figures: bool
) -> tuple[Any, dict[str, Any] | None, str | None]:
    """One mode of a comparison, in a worker process: simulate and write its run directory.

    Returns ``(run, summary, None)``, or ``(None, None, message)`` for a dancempc error (not
    all its subclasses survive pickling).
    """
    from dancempc import metrics, rundir, simulate
    from dancempc.config import dump

    try:
        result = simulate.run(experiment)
    except DanceMpcError as error:
        return None, None, str(error)
    computed = metrics.compute(result)
    config_text = dump(result.config)  # once, for metrics.json and config.yaml
    values = rundir.summary(result, computed, config_text)
    run_figures = _import_plots().run_figures if figures else None
    rundir.write_run(
        result, computed, out_dir, figures=run_figures, run_summary=values,
        config_text=config_text,
    )  # fmt: skip
    return result, values, None


def _save_comparison_figure(runs: dict[str, Any], name: str, out_dir: Path) -> Path:
    """Draw and save one comparison figure (in a worker process: they are drawn side by side)."""
    plots = _import_plots()
    return plots.save_figures(plots.comparison_figures(runs, [name]), out_dir)[0]


def _import_plots() -> Any:
    """:mod:`dancempc.plots` (importing matplotlib takes a good part of a second).

    SIGTERM and SIGINT are held back while it imports (main thread): raised inside the
    initialisation of matplotlib's C++ extension (ft2font), the interrupt made the interpreter
    abort at exit (SIGABRT instead of a clean 143). A held signal goes to its own handler right
    after the import, so it unwinds as usual.
    """
    if threading.current_thread() is not threading.main_thread():
        from dancempc import plots

        return plots
    pending: list[signal.Signals] = []

    def hold(signum: int, frame: Any) -> None:
        pending.append(signal.Signals(signum))

    held = (signal.SIGTERM, signal.SIGINT)
    previous = {sig: signal.signal(sig, hold) for sig in held}
    try:
        from dancempc import plots
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if pending:
        handler = previous[pending[0]]
        if callable(handler):
            handler(pending[0], None)
        else:  # SIG_DFL / SIG_IGN: let the system act on it as it would have
            signal.raise_signal(pending[0])
    return plots


def _import_and_warm_plots() -> None:
    """:func:`_import_plots`, then :func:`dancempc.plots.warm_up` (for the figure workers)."""
    _import_plots().warm_up()


def cmd_compare(args: argparse.Namespace) -> int:
    """``dancempc compare EXPERIMENT.yaml [--out DIR] [--seed N | --seeds N ...]``.

    Every mode on the same scenario, each simulated and written by a worker process
    (``--workers``); with ``--seeds``/``--seed-list`` a campaign over seeds.
    """
    if len(args.modes) < 2 or len(set(args.modes)) != len(args.modes):
        raise _BadArgumentsError(f"--modes needs two or more distinct modes of {list(MODES)}")
    seeds = _seed_list(args)
    from dancempc.figure_process import COMPARISON_FIGURES, FigureProcess

    workers = args.workers or _compare_workers(len(args.modes), os.cpu_count() or 1)
    lanes = min(workers, os.cpu_count() or 1, len(COMPARISON_FIGURES))
    # With worker processes, the comparison figures are drawn by a process forked now, before
    # this one imports anything heavy: it imports matplotlib on another core while this one
    # imports the simulation's modules (one core), instead of alongside the runs later.
    drawer = None
    from dancempc.lazy_imports import defer_numpy_extras

    # NumPy (both processes need it: imported once, before the fork), its f2py and testing
    # left unloaded before SciPy's import would load them (~60 ms)
    defer_numpy_extras()
    if seeds is None and args.figures != "none" and workers > 1:
        drawer = FigureProcess(lanes)
    try:
        return _compare(args, seeds, workers, lanes, drawer)
    finally:
        if drawer is not None:
            drawer.close()


def _compare(
    args: argparse.Namespace,
    seeds: list[int] | None,
    workers: int,
    lanes: int,
    drawer: FigureProcess | None,
) -> int:
    """:func:`cmd_compare` after the checks, its figures drawn by ``drawer`` if given."""
    from dancempc import provenance

    # The git provenance of every run directory (three git processes) waits on git while this
    # thread imports; done before the fork, the workers inherit it.
    git = threading.Thread(target=provenance.git_state, name="git-provenance", daemon=True)
    git.start()
    # imported before the fork (campaign: the runs' metrics and the pool)
    from dancempc import campaign, rundir, simulate  # noqa: F401

    git.join()
    if seeds is not None:
        return cmd_campaign(args, seeds)
    base = _load_config(args.experiment, None, args.seed, args.overrides)
    out = rundir.check_output_dir(  # before simulating (issue 15)
        Path(args.out) if args.out else rundir.default_run_dir(base.name, "compare")
    )
    experiments = [base.with_updates({"corrector.mode": mode}) for mode in args.modes]
    simulate.preload(experiments)  # once here, not in every forked worker (~0.25 s CPU each)
    from dancempc.clock import one_blas_thread

    # One BLAS thread here and in the forked workers, as in every simulation (simulate.run):
    # their BLAS calls are small (the QP's matrices), and after each one OpenBLAS's other
    # threads spin, waiting for the next, on the cores the runs share (5 % of the command's CPU
    # time, perf).
    with one_blas_thread(), rundir.atomic_directory(out) as tmp:
        try:
            values, figures = _compare_into(args, experiments, workers, lanes, drawer, tmp)
        finally:
            if drawer is not None:  # every lane gone before an interrupt removes tmp
                drawer.close()
    _print_table(values)
    print(f"\nrun directories: {'  '.join(str(out / mode) for mode in args.modes)}")
    if figures:
        print(f"figures: {', '.join(str(out / 'comparison' / f.name) for f in figures)}")
    if args.figures != "all":
        print(f"(each run's Fig. 2-5: dancempc plot {out}, or compare --figures all)")
    return EXIT_OK


def _compare_into(
    args: argparse.Namespace,
    experiments: list[Any],
    workers: int,
    lanes: int,
    drawer: FigureProcess | None,
    tmp: Path,
) -> tuple[dict[str, dict[str, Any]], list[Path]]:
    """Simulate every mode into ``tmp`` and draw the comparison; the summaries, the figures."""
    from dancempc import campaign, rundir
    from dancempc.figure_process import (
        COMPARISON_FIGURE_AXES,
        COMPARISON_FIGURES,
        assign_lanes,
        figure_runs,
    )

    calls = [(e, tmp / e.corrector.mode, args.figures == "all") for e in experiments]
    update, close = _progress_bar(f"{experiments[0].name} modes", unit="run")
    try:
        # Forked workers start with this process's imports (simulate's, above) already
        # done; meanwhile this process imports what the comparison figures need (unless the
        # figure process does).
        done = campaign.map_local(
            _compare_mode, calls, workers, update, start_method="fork",
            meanwhile=(
                _import_and_warm_plots if args.figures != "none" and drawer is None else None
            ),
            costs=[_mode_cost(mode) for mode in args.modes],
        )  # fmt: skip
    finally:
        close()
    results, values = {}, {}
    for mode, (run, summary, error) in zip(args.modes, done, strict=True):
        if summary is None:
            raise DanceMpcError(str(error))
        results[mode], values[mode] = run, summary
    comparison = tmp / "comparison"
    comparison.mkdir()
    rundir.respect_umask(comparison)
    rundir.write_json(comparison / "comparison.json", values)
    figures: list[Path] = []
    if args.figures != "none":
        names = COMPARISON_FIGURES
        if drawer is not None:
            groups = assign_lanes({n: COMPARISON_FIGURE_AXES[n] for n in names}, lanes)
            saved = drawer.draw(figure_runs(results), groups, comparison)
            figures = [saved[name] for name in names]
        else:
            figures = campaign.map_local(
                _save_comparison_figure, [(results, name, comparison) for name in names],
                lanes, start_method="fork", costs=[COMPARISON_FIGURE_AXES[n] for n in names],
            )  # fmt: skip
    (comparison / "table.txt").write_text(_table_text(values))
    return values, figures


def _table_text(values: dict[str, dict[str, Any]]) -> str:
    notes = "".join(f"note: {line}\n" for line in _outcome_lines(values))
    return format_table(values) + "\n" + notes


def cmd_plot(args: argparse.Namespace) -> int:
    """``dancempc plot RUN_OR_COMPARE_DIR``: regenerate the figures; print the metrics."""
    from dancempc import plots, rundir

    path = Path(args.run_dir)
    if rundir.is_run_dir(path):
        run = rundir.read_run(path)
        summary = _read_summary(path)  # a malformed metrics.json fails before any figure
        figures = plots.save_figures(plots.run_figures(run), path)
        _print_table({run.mode: summary})
    elif path.is_dir() and rundir.is_compare_dir(path):
        modes = sorted(p for p in path.iterdir() if rundir.is_run_dir(p))
        runs = {p.name: rundir.read_run(p) for p in modes}
        values = {p.name: _read_summary(p) for p in modes}
        figures = []
        for p in modes:
            figures += plots.save_figures(plots.run_figures(runs[p.name]), p)
        figures += plots.save_figures(plots.comparison_figures(runs), path / "comparison")
        (path / "comparison" / "table.txt").write_text(_table_text(values))
        _print_table(values)
    else:
        return _fail(
            f"{path} is neither a run directory (config.yaml, timeseries.csv, metrics.json) nor "
            "a compare directory (one run directory per mode and comparison/)"
        )
    print("\nfigures:")
    for figure in figures:
        print(f"  {figure}")
    return EXIT_OK


def _read_summary(path: Path) -> dict[str, Any]:
    from dancempc import rundir

    try:
        values = json.loads((path / "metrics.json").read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise DanceMpcError(f"{path / 'metrics.json'} is malformed: {error}") from None
    if not isinstance(values, dict):
        raise DanceMpcError(
            f"{path / 'metrics.json'} is malformed: a JSON object of metrics, got "
            f"{type(values).__name__}"
        )
    if "outcome" not in values:  # written before outcomes were recorded
        run = rundir.read_run(path)
        from dancempc.outcome import judge

        values["outcome"] = judge(run.data, run.config.dt_s).as_dict()
    return values


SUBCOMMAND_MODULES: dict[str, tuple[str, ...]] = {
    "dancempc.estimate_cli": ("estimate",),
    "dancempc.tune_cli": ("tune",),
    "dancempc.runtime.cli": ("serve", "sim-robot"),
    "dancempc.view_cli": ("view",),
    "dancempc.daqp_cli": ("daqp-sources",),
}
"""Modules that register their own subcommands with ``add_parser(subparsers)``, and which."""

CORE_COMMANDS = ("run", "compare", "plot")
"""Subcommands defined here: with one of them, the other modules are not imported at all."""

FIGURE_CHOICES = ("comparison", "all", "none")
"""``compare --figures``: which figures a comparison draws."""


def build_parser(with_modules: bool = True, command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every subcommand.

    Without ``with_modules`` only this module's (run, compare, plot). With a ``command`` that a
    module of :data:`SUBCOMMAND_MODULES` registers, only that module is imported (``serve``
    needs neither the tuner's Optuna side nor the estimators); any other ``command`` (None, a
    typo) imports every module, so that help and errors list every subcommand.
    """
    parser = argparse.ArgumentParser(
        prog="dancempc", description="Trajectory correction for a dance-partner robot."
    )
    from dancempc import __version__

    parser.add_argument("--version", action="version", version=f"dancempc {__version__}")
    _add_verbosity(parser, "")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run one experiment")
    p.add_argument("experiment", help="experiment YAML")
    p.add_argument("--mode", choices=list(MODES), default=None, help="override the mode")
    p.add_argument("--out", default=None, help="run directory (default runs/<name>-<mode>-<ts>)")
    p.add_argument("--seed", type=int, default=None, help="override the seed")
    add_set_option(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("compare", help="paper vs MPC on the same scenario")
    p.add_argument("experiment", help="experiment YAML")
    p.add_argument("--out", default=None, help="output directory")
    p.add_argument("--seed", type=int, default=None, help="override the seed")
    p.add_argument(
        "--modes",
        nargs="+",
        choices=list(MODES),
        default=list(MODES),
        help="modes to compare, baseline first (default: all; differences are last - first)",
    )
    p.add_argument(
        "--figures",
        choices=FIGURE_CHOICES,
        default="comparison",
        help="comparison (default): the overlays of every mode in comparison/, drawn once; all: "
        "also each run directory's Fig. 2-5 (what `dancempc plot DIR` draws later); none: no "
        "figures (scripts)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        metavar="N",
        help="a campaign on seeds 0..N-1 (N at most 100,000)",
    )
    p.add_argument("--seed-list", default=None, metavar="S,S,...", help="a campaign on these seeds")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="K",
        help="local worker processes (default: one comparison runs each mode in its own "
        "process, or all in this process on one core; a campaign runs in this process)",
    )
    p.add_argument(
        "--scheduler", default=None, metavar="tcp://HOST:PORT", help="run on a Dask cluster"
    )
    add_set_option(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser(
        "plot", help="regenerate the figures of a run or compare directory; print its metrics"
    )
    p.add_argument("run_dir", help="a run directory or a compare directory (dancempc compare)")
    p.set_defaults(func=cmd_plot)

    import importlib

    owners = [m for m, commands in SUBCOMMAND_MODULES.items() if command in commands]
    for name in (owners or list(SUBCOMMAND_MODULES)) if with_modules else ():
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name != name:
                raise
            continue
        if hasattr(module, "add_parser"):
            module.add_parser(sub)
    for name, subparser in sub.choices.items():  # -v/-q after the subcommand too, for every one
        _add_verbosity(subparser, "_sub")
        has_set = any("--set" in a.option_strings for a in subparser._actions)
        if name in SET_COMMANDS and not has_set:
            add_set_option(subparser)
    return parser


def _add_verbosity(parser: argparse.ArgumentParser, suffix: str) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` counters (before and after the subcommand add up)."""
    group = parser.add_argument_group("output")
    group.add_argument(
        "-v", "--verbose", dest=f"verbose{suffix}", action="count", default=0,
        help="more logging (-vv: debug)",
    )  # fmt: skip
    group.add_argument(
        "-q", "--quiet", dest=f"quiet{suffix}", action="count", default=0,
        help="less output: no progress bar, errors only (-qq: critical only)",
    )  # fmt: skip


def verbosity(args: argparse.Namespace) -> int:
    """Net verbosity: +1 per -v, -1 per -q, wherever they were given."""
    return (
        getattr(args, "verbose", 0)
        + getattr(args, "verbose_sub", 0)
        - getattr(args, "quiet", 0)
        - getattr(args, "quiet_sub", 0)
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dancempc`` command."""
    words = list(sys.argv[1:] if argv is None else argv)
    command = next((w for w in words if not w.startswith("-")), None)
    parser = build_parser(with_modules=command not in CORE_COMMANDS, command=command)
    args = parser.parse_args(words)
    os.environ.setdefault("MPLBACKEND", "Agg")  # the command line draws to files only
    level = verbosity(args)
    logging.basicConfig(
        level=logging.WARNING - 10 * max(-2, min(level, 2)),
        format="%(levelname)s %(name)s: %(message)s",
    )
    global _QUIET
    _QUIET = level < 0
    _OVERRIDES[:] = getattr(args, "overrides", [])
    previous = (
        _install_sigterm() if args.command in ("run", "compare", "serve", "sim-robot") else None
    )
    try:
        return int(args.func(args))
    except DanceMpcError as error:
        return _fail(str(error))
    except FileExistsError as error:
        return _fail(str(error))
    except KeyboardInterrupt as error:
        print("dancempc: interrupted; no partial output was kept", file=sys.stderr)
        return 128 + int(getattr(error, "signum", signal.SIGINT))
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if argv is None:
            _before_exit()


def _before_exit() -> None:
    """The command is done and the process ends: its objects out of the collector's sight.

    The interpreter's finalisation runs full garbage collections over every object while it
    takes the modules apart, a heap the system frees at once anyway: 0.1-0.3 s of CPU after a
    ``compare`` (matplotlib, Pinocchio, CasADi, the runs), on the command's wall time. Frozen
    (``gc.freeze``), they are skipped; only for the command line (``argv`` None), never for a
    caller of :func:`main` that goes on.
    """
    import gc

    gc.freeze()


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so atomic run directories clean up (issue 8)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated(signum)


def _install_sigterm() -> Any:
    """Make SIGTERM unwind like SIGINT (only possible in the main thread); return the old one."""
    try:
        return signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread
        return None


if __name__ == "__main__":
    sys.exit(main())
