"""Campaigns: one experiment on many seeds in every mode, with paired statistics.

A campaign runs each (seed, mode) of an experiment, where the seed draws the sensor noise and the
person (:mod:`dancempc.variability`), so the modes meet the same person and the same noise on each
seed and can be compared pair by pair. The runs go in this process, in a pool of local worker
processes, or on a Dask cluster; each run's task carries the whole validated config (not a path),
and its metrics depend only on (config, seed, mode), so the engine does not change them (the
machine-dependent timing metrics aside, see :data:`TIMING_METRICS`).

Statistics (:func:`statistics`), per metric: mean, standard deviation and a 95 % bootstrap
confidence interval of the mean per mode; the paired difference ``mpc - paper`` (mean and its 95 %
bootstrap CI, resampling seeds) and the two-sided Wilcoxon signed-rank p-value of that difference
(SciPy). Only seeds on which both modes ran are paired.
"""

from __future__ import annotations

import contextlib
import csv
import gc
import logging
import math
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from dancempc.metrics import METRIC_NAMES, METRICS
from dancempc.modes import MODES

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from dancempc.config import ExperimentConfig

__all__ = [
    "CONFIDENCE",
    "FIGURE_METRICS",
    "TIMING_METRICS",
    "CampaignResult",
    "SeedResult",
    "format_statistics",
    "map_local",
    "run_campaign",
    "run_task",
    "statistics",
    "statistics_figure",
    "write_per_seed",
]

log = logging.getLogger(__name__)

CONFIDENCE = 0.95
"""Confidence level of every interval."""
BOOTSTRAP_RESAMPLES = 10_000
"""Bootstrap resamples per interval."""
BOOTSTRAP_SEED = 0
"""Seed of the bootstrap's resampling (the statistics of the same results are reproducible)."""
TIMING_METRICS = tuple(m.name for m in METRICS if m.timing)
"""Metrics that measure the machine, not the controller: they differ between engines and runs."""
FIGURE_METRICS = (
    "force_rms_n",
    "effort_j",
    "track_rms_m",
    "track_final_m",
    "jerk_rms_mps3",
    "beat_lag_max_s",
)
"""The metrics the statistics figure shows (those present in the results)."""
Progress = Callable[[int, int], None]
T = TypeVar("T")


@dataclass(frozen=True)
class SeedResult:
    """The outcome of one (seed, mode) run: its metrics, or the error that stopped it."""

    seed: int
    mode: str
    metrics: dict[str, Any] | None
    draws: dict[str, float] = field(default_factory=dict)
    error: str | None = None

    @property
    def ok(self) -> bool:
        """True when the run finished and has metrics."""
        return self.metrics is not None


def run_task(config_data: dict[str, Any], seed: int, mode: str) -> SeedResult:
    """Run one (seed, mode) of a config given as its ``model_dump`` (picklable, engine-agnostic).

    Never raises for a failing run: the error is returned in the result (a failed seed is reported,
    not fatal to the campaign).
    """
    try:
        from threadpoolctl import threadpool_limits

        from dancempc import config as cfg
        from dancempc import metrics, simulate, variability

        config = cfg.load_dict(config_data, source=f"campaign seed {seed} [{mode}]")
        config = config.with_updates({"seed": seed, "corrector.mode": mode})
        draws = variability.draw(config)
        # One BLAS thread on every engine: a multi-threaded BLAS may sum in another order and
        # change the last bits, and a Dask worker runs single-threaded BLAS by default.
        with threadpool_limits(limits=1):
            values = metrics.compute(simulate.run(config))
        return SeedResult(seed, mode, values, draws)
    except Exception as error:  # noqa: BLE001 - reported per seed, the campaign goes on
        log.debug("seed %d [%s] failed:\n%s", seed, mode, traceback.format_exc())
        return SeedResult(seed, mode, None, {}, f"{type(error).__name__}: {error}")


def _tasks(seeds: Sequence[int], modes: Sequence[str]) -> list[tuple[int, str]]:
    return [(seed, mode) for seed in seeds for mode in modes]


def map_local(
    fn: Callable[..., T],
    calls: Sequence[tuple[Any, ...]],
    workers: int,
    progress: Progress | None = None,
    start_method: str = "spawn",
    meanwhile: Callable[[], object] | None = None,
    costs: Sequence[float] | None = None,
) -> list[T]:
    """``[fn(*args) for args in calls]``, in this process or in a pool of local processes.

    Parameters
    ----------
    fn
        A module-level function (the pool pickles it by name) whose arguments and result pickle.
    calls
        The arguments of each call.
    workers
        Processes (1: in this process, in order).
    progress
        Called as ``progress(done, total)`` after each call.
    start_method
        ``"spawn"``: fresh interpreters, no inherited threads or solver state; each worker pays
        the imports once and then runs many calls. ``"fork"`` (on Linux; elsewhere spawn, as
        macOS's system libraries are not fork-safe): workers start as copies of this process,
        with its imports already done, which is much the cheaper start for a few calls; the
        caller must not have built any solver or thread that a copy would share.
    meanwhile
        Called in this process while the workers run (after the calls with ``workers == 1``):
        work of its own that overlaps theirs, e.g. an import.
    costs
        A rough cost of each call: the pool starts the costliest first, so that no long call
        starts last (the results keep the order of ``calls``).

    Returns
    -------
    list
        The results in the order of ``calls``. An exception of a call is raised here; an
        interrupt stops the workers at once.
    """
    if workers == 1:
        results = []
        for i, args in enumerate(calls):
            results.append(fn(*args))
            if progress is not None:
                progress(i + 1, len(calls))
        if meanwhile is not None:
            meanwhile()
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if start_method == "fork" and sys.platform != "linux":
        start_method = "spawn"
    context = multiprocessing.get_context(start_method)
    out: list[Any] = [None] * len(calls)
    order = list(range(len(calls)))
    if costs is not None:
        order.sort(key=lambda i: -costs[i])  # stable: equal costs keep their order
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_release_interrupts
    )
    with _heap_frozen(start_method == "fork"):
        try:
            # The workers are started (forked) inside submit. An interrupt handled between a fork
            # and the pool's record of the new process left that worker unknown to the clean-up
            # below, alive after this process ended (and running its call): the interrupts wait
            # until every worker is recorded, then arrive here. The workers unblock them first.
            with _interrupts_held():
                futures = {pool.submit(fn, *calls[i]): i for i in order}
            if meanwhile is not None:
                meanwhile()
            for done, future in enumerate(as_completed(futures)):
                out[futures[future]] = future.result()
                if progress is not None:
                    progress(done + 1, len(calls))
        except BaseException:
            # Not the pool's own shutdown, which would wait for the running calls to finish; and
            # killed (a worker survives a signal that interrupts its call, to take the next call),
            # and gone before the caller cleans up what they were writing.
            processes = list(getattr(pool, "_processes", {}).values())
            for process in processes:
                process.kill()
            for process in processes:
                process.join(timeout=10.0)
            # A worker killed while it wrote its result leaves the pool's reader thread waiting
            # for the rest of that message, and the interpreter's exit joins that thread: it
            # hung for good. With this process's own end of the result pipe closed (the
            # workers' ends died with them) the read ends at EOF, and the thread winds up as
            # for a broken pool.
            writer = getattr(getattr(pool, "_result_queue", None), "_writer", None)
            if writer is not None:
                writer.close()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
        return out


@contextlib.contextmanager
def _heap_frozen(frozen: bool) -> Iterator[None]:
    """The objects of this process moved out of the garbage collector's sight inside the block.

    Forked workers then start with them frozen (``gc.freeze``): a collection in a worker (or in
    this process meanwhile, e.g. importing matplotlib) traverses only the objects made since,
    not every module, config and plant model already loaded (tens of milliseconds each full
    collection), and does not write to the pages the workers share with this process. The
    objects are handed back to the collector at the end.
    """
    if not frozen:
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


_INTERRUPTS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM") if hasattr(signal, n))
_MASKS = hasattr(signal, "pthread_sigmask")  # POSIX


@contextlib.contextmanager
def _interrupts_held() -> Iterator[None]:
    """SIGINT and SIGTERM blocked inside the block (main thread, POSIX); delivered at its end."""
    if not _MASKS or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _INTERRUPTS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _release_interrupts() -> None:
    """In a new worker: unblock SIGINT and SIGTERM (a worker inherits the blocked mask)."""
    if _MASKS:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _INTERRUPTS)


def _run_local(
    data: dict[str, Any], tasks: list[tuple[int, str]], workers: int, progress: Progress | None
) -> list[SeedResult]:
    return map_local(run_task, [(data, seed, mode) for seed, mode in tasks], workers, progress)


def _run_dask(
    data: dict[str, Any], tasks: list[tuple[int, str]], scheduler: str, progress: Progress | None
) -> list[SeedResult]:
    try:
        from distributed import Client, as_completed
    except ImportError as error:  # pragma: no cover - a declared dependency
        raise RuntimeError(
            "a Dask scheduler needs the 'distributed' package: pip install 'dask[distributed]'"
        ) from error
    out: list[SeedResult] = []
    with Client(scheduler, timeout="30s") as client:
        futures = [
            client.submit(run_task, data, seed, mode, pure=False, key=f"dancempc-{seed}-{mode}")
            for seed, mode in tasks
        ]
        for i, future in enumerate(as_completed(futures)):
            out.append(future.result())
            if progress is not None:
                progress(i + 1, len(tasks))
    return out


@dataclass(frozen=True)
class CampaignResult:
    """Every (seed, mode) result of a campaign, ordered by seed then mode."""

    config: ExperimentConfig
    seeds: tuple[int, ...]
    modes: tuple[str, ...]
    results: tuple[SeedResult, ...]

    @property
    def failed(self) -> list[SeedResult]:
        """The runs that did not finish."""
        return [r for r in self.results if not r.ok]

    def values(self, metric: str, mode: str, seeds: Iterable[int]) -> np.ndarray:
        """One metric of one mode on the given seeds (in that order)."""
        by_seed = {r.seed: r for r in self.results if r.mode == mode and r.ok}
        values = [by_seed[s].metrics[metric] for s in seeds]  # type: ignore[index]
        return np.asarray([math.nan if v is None else float(v) for v in values])

    def paired_seeds(self) -> list[int]:
        """Seeds on which every mode finished."""
        ok = {(r.seed, r.mode) for r in self.results if r.ok}
        return [s for s in self.seeds if all((s, m) in ok for m in self.modes)]


def run_campaign(
    config: ExperimentConfig,
    seeds: Sequence[int],
    modes: Sequence[str] = MODES,
    workers: int = 1,
    scheduler: str | None = None,
    progress: Progress | None = None,
) -> CampaignResult:
    """Run ``config`` on every seed in every mode.

    Parameters
    ----------
    config
        The experiment (its own seed and mode are replaced by each task's).
    seeds
        The seeds, each >= 0, no repeats.
    modes
        Corrector modes; the first is the baseline of the paired differences.
    workers
        Local processes (1: in this process). Ignored with ``scheduler``.
    scheduler
        Address of a running Dask scheduler (``tcp://HOST:PORT``), or None for local workers.
    progress
        Called as ``progress(done, total)`` after each run.

    Raises
    ------
    ValueError
        For no seeds, repeated or negative seeds, fewer than two modes or ``workers < 1``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("a campaign needs at least one seed")
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds must be distinct and >= 0, got {seeds}")
    if len(modes) < 2 or len(set(modes)) != len(modes):
        raise ValueError(f"a campaign compares at least two distinct modes, got {list(modes)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    data = config.model_dump(mode="json")
    tasks = _tasks(seeds, modes)
    if scheduler is not None:
        results = _run_dask(data, tasks, scheduler, progress)
    else:
        results = _run_local(data, tasks, min(workers, len(tasks)), progress)
    order = {task: i for i, task in enumerate(tasks)}
    results.sort(key=lambda r: order[(r.seed, r.mode)])
    for r in results:
        if not r.ok:
            log.warning("seed %d [%s] failed: %s", r.seed, r.mode, r.error)
    return CampaignResult(config, tuple(seeds), tuple(modes), tuple(results))


# ------------------------------------------------------------------------------ statistics


def _bootstrap_ci(values: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean (resampling the entries); a point for n < 2."""
    if values.size == 0:
        return math.nan, math.nan
    if values.size < 2 or np.all(values == values[0]):
        m = float(np.mean(values))
        return m, m
    from scipy.stats import bootstrap

    res = bootstrap(
        (values,),
        np.mean,
        confidence_level=CONFIDENCE,
        n_resamples=BOOTSTRAP_RESAMPLES,
        method="percentile",
        vectorized=True,
        rng=rng,
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _summary(values: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
    low, high = _bootstrap_ci(values, rng)
    return {
        "mean": float(np.mean(values)) if values.size else math.nan,
        "std": float(np.std(values, ddof=1)) if values.size > 1 else 0.0,
        "ci95_low": low,
        "ci95_high": high,
    }


def _wilcoxon(difference: np.ndarray) -> float:
    """Two-sided Wilcoxon signed-rank p-value; 1.0 when every difference is zero."""
    nonzero = difference[difference != 0.0]
    if nonzero.size == 0:
        return 1.0
    from scipy.stats import wilcoxon

    return float(wilcoxon(difference, zero_method="wilcox", alternative="two-sided").pvalue)


def statistics(
    result: CampaignResult, metrics: Sequence[str] | None = None
) -> dict[str, dict[str, Any]]:
    """Per metric: each mode's summary, the paired difference (last mode - first) and its p-value.

    ``{metric: {paper: {mean, std, ci95_low, ci95_high}, mpc: {...}, difference: {mean,
    ci95_low, ci95_high}, p_value, n}}`` over the seeds on which every mode finished.
    """
    names = [m for m in (metrics or METRIC_NAMES)]
    seeds = result.paired_seeds()
    base, other = result.modes[0], result.modes[-1]
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        rng = np.random.default_rng(BOOTSTRAP_SEED)
        entry: dict[str, Any] = {}
        columns = {mode: result.values(name, mode, seeds) for mode in result.modes}
        for mode in result.modes:
            entry[mode] = _summary(columns[mode], rng)
        diff = columns[other] - columns[base]
        low, high = _bootstrap_ci(diff, rng)
        entry["difference"] = {
            "mean": float(np.mean(diff)) if diff.size else math.nan,
            "ci95_low": low,
            "ci95_high": high,
        }
        entry["p_value"] = _wilcoxon(diff) if diff.size else math.nan
        entry["n"] = len(seeds)
        out[name] = entry
    return out


def format_statistics(
    stats: dict[str, dict[str, Any]], modes: Sequence[str], keys: Sequence[str] | None = None
) -> str:
    """An aligned text table: mean [95 % CI] per mode, the paired difference and its p-value."""
    base, other = modes[0], modes[-1]
    units = {m.name: m.unit for m in METRICS}
    header = ["metric", "unit", *modes, f"{other} - {base}", "p"]
    rows = []
    for name in keys or list(stats):
        if name not in stats:
            continue
        e = stats[name]
        cells = [name, units.get(name, "")]
        for mode in modes:
            s = e[mode]
            cells.append(f"{s['mean']:.4g} [{s['ci95_low']:.4g}, {s['ci95_high']:.4g}]")
        d = e["difference"]
        cells.append(f"{d['mean']:+.4g} [{d['ci95_low']:+.4g}, {d['ci95_high']:+.4g}]")
        cells.append(f"{e['p_value']:.2g}")
        rows.append(cells)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("-" * len(lines[0]))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    n = next(iter(stats.values()))["n"] if stats else 0
    lines.append(f"(n = {n} paired seeds; mean [{CONFIDENCE:.0%} bootstrap CI]; p: Wilcoxon)")
    return "\n".join(lines)


def write_per_seed(result: CampaignResult, path: Path) -> None:
    """``per_seed.csv``: one row per (seed, mode): every metric, the draws, any error.

    A metric the run left null (partner_lag_s without a leading partner) or a failed run's is an
    empty cell.
    """
    draw_keys = sorted({k for r in result.results for k in r.draws})
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["seed", "mode", *METRIC_NAMES, *(f"draw:{k}" for k in draw_keys), "error"])
        for r in result.results:
            values = [
                ""
                if r.metrics is None or r.metrics.get(name) is None  # failed, or null
                else repr(_plain(r.metrics[name]))
                for name in METRIC_NAMES
            ]
            draws = [repr(r.draws[k]) if k in r.draws else "" for k in draw_keys]
            writer.writerow([r.seed, r.mode, *values, *draws, r.error or ""])


def _plain(value: Any) -> Any:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def statistics_figure(
    result: CampaignResult,
    stats: dict[str, dict[str, Any]],
    metrics: Sequence[str] = FIGURE_METRICS,
) -> Figure:
    """Per metric: each mode's per-seed values (box + paired lines) and the paired differences.

    Returns the figure (the caller saves it); no pyplot, so no backend is switched.
    """
    from matplotlib.figure import Figure

    names = [m for m in metrics if m in stats]
    seeds = result.paired_seeds()
    base, other = result.modes[0], result.modes[-1]
    units = {m.name: m.unit for m in METRICS}
    fig = Figure(figsize=(2.6 * max(len(names), 1), 6.0), layout="constrained")
    axes = fig.subplots(2, max(len(names), 1), squeeze=False)
    for j, name in enumerate(names):
        top, bottom = axes[0, j], axes[1, j]
        columns = [result.values(name, mode, seeds) for mode in result.modes]
        top.boxplot(columns, tick_labels=list(result.modes), showfliers=False)
        stacked = np.vstack(columns)
        positions = np.arange(1, len(result.modes) + 1)
        for k in range(stacked.shape[1]):
            top.plot(positions, stacked[:, k], color="0.6", lw=0.5, alpha=0.6)
        top.set_title(name, fontsize=9)
        top.set_ylabel(units.get(name, ""), fontsize=8)
        diff = columns[-1] - columns[0]
        jitter = np.random.default_rng(0).uniform(-0.08, 0.08, diff.size)
        bottom.scatter(jitter, diff, s=8, color="tab:blue", alpha=0.7)
        d = stats[name]["difference"]
        bottom.errorbar(
            [0.25],
            [d["mean"]],
            yerr=[[d["mean"] - d["ci95_low"]], [d["ci95_high"] - d["mean"]]],
            fmt="o",
            color="tab:red",
            capsize=4,
        )
        bottom.axhline(0.0, color="k", lw=0.8)
        bottom.set_xlim(-0.3, 0.5)
        bottom.set_xticks([])
        bottom.set_title(f"{other} - {base}: p = {stats[name]['p_value']:.2g}", fontsize=8)
    fig.suptitle(
        f"{result.config.name}: {len(seeds)} paired seeds "
        f"(red: mean difference, {CONFIDENCE:.0%} bootstrap CI)",
        fontsize=10,
    )
    return fig
