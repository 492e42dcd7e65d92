"""Comparison figures drawn by processes that import matplotlib while the runs are simulated.

``dancempc compare`` imports its simulation's modules (configs, SciPy, Pinocchio, the MPC) on
one core before it forks the runs, and importing matplotlib takes about as long: a
:class:`FigureProcess` started first imports it on the other core meanwhile, instead of in this
process while the runs share the cores. It draws from :class:`FigureRun` records, plain data
that it unpickles with matplotlib and :mod:`dancempc.plots` alone (no config models, no SciPy).

The process forks its drawing lanes once it has imported matplotlib (one per figure drawn at
the same time); each lane draws one job and ends. Nothing is drawn or written before
:meth:`FigureProcess.draw` hands out the jobs, and :meth:`FigureProcess.close` kills every lane
and waits until each is gone, so a caller that removes the output directory afterwards (an
interrupt) finds nothing written into it later.
"""

from __future__ import annotations

import gc
import logging
import os
import pickle
import signal
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, Pipe
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dancempc.errors import DanceMpcError

if TYPE_CHECKING:
    import numpy as np

    from dancempc.outcome import Outcome
    from dancempc.simulate import Run

__all__ = [
    "COMPARISON_FIGURES",
    "COMPARISON_FIGURE_AXES",
    "FigureProcess",
    "FigureRun",
    "assign_lanes",
    "figure_runs",
]

log = logging.getLogger(__name__)

COMPARISON_FIGURES = ("top_view.png", "velocity_wheels.png", "force_pitch_solve.png")
"""File names of :func:`dancempc.plots.comparison_figures` (a compare directory's
``comparison/``)."""
COMPARISON_FIGURE_AXES = {"top_view.png": 1, "velocity_wheels.png": 2, "force_pitch_solve.png": 5}
"""Axes of each comparison figure: roughly its drawing cost (``compare`` starts the costliest
first)."""


@dataclass(frozen=True)
class FigureRun:
    """What the comparison figures read from one run (:func:`dancempc.plots.comparison_figures`).

    Attributes
    ----------
    mode
        The corrector mode that ran.
    name
        The experiment's name.
    data
        The run's time series (:attr:`dancempc.simulate.Run.data`).
    outcome
        How the run ended (:func:`dancempc.outcome.judge`).
    waypoints
        (M, 3) desired waypoints (x [m], y [m], theta [rad]).
    time_budget_s
        ``solver.time_budget_s`` [s].
    speed_limit_mps
        ``corrector.mpc.speed_limit_mps`` [m/s].
    partner_path_m
        (T, 2) a leading partner's intended position (x, y) at each tick [m], or None.
    """

    mode: str
    name: str
    data: Mapping[str, np.ndarray]
    outcome: Outcome
    waypoints: np.ndarray
    time_budget_s: float
    speed_limit_mps: float
    partner_path_m: np.ndarray | None = None

    @classmethod
    def of(cls, run: Run, partner: bool = True) -> FigureRun:
        """The figure data of ``run``; ``partner``: also its leading partner's path (if any)."""
        import numpy as np

        from dancempc.outcome import judge

        config = run.config
        path = None
        if partner and config.human.kind == "leading" and config.human.leading is not None:
            from dancempc.human import LeadingPartner

            leader = LeadingPartner(config.human.leading, run.reference, [])
            path = np.array([leader.intended_position(t) for t in run.data["t_s"]])
        return cls(
            mode=run.mode,
            name=config.name,
            data=run.data,
            outcome=judge(run.data, config.dt_s),
            waypoints=run.reference.waypoints,
            time_budget_s=config.solver.time_budget_s,
            speed_limit_mps=config.corrector.mpc.speed_limit_mps,
            partner_path_m=path,
        )


def figure_runs(runs: Mapping[str, Run | FigureRun]) -> dict[str, FigureRun]:
    """The figure data of each run (what the comparison figures read), by mode.

    Only the first run's leading partner path is computed (the top view draws that one).
    """
    return {
        mode: r if isinstance(r, FigureRun) else FigureRun.of(r, partner=i == 0)
        for i, (mode, r) in enumerate(runs.items())
    }


def assign_lanes(costs: Mapping[str, float], lanes: int) -> list[list[str]]:
    """The names split into ``lanes`` groups of about equal total cost, costliest first.

    Each name goes to the group with the least cost so far (ties: the first); a group's names
    keep the order in which they were assigned. Empty groups are dropped.
    """
    groups: list[list[str]] = [[] for _ in range(max(1, lanes))]
    load = [0.0] * len(groups)
    for name in sorted(costs, key=lambda n: -costs[n]):  # stable: equal costs keep their order
        i = load.index(min(load))
        groups[i].append(name)
        load[i] += costs[name]
    return [g for g in groups if g]


class FigureProcess:
    """A forked process that imports :mod:`dancempc.plots` now and draws comparison figures later.

    Start it before this process imports much (a fork copies what is loaded): it imports
    matplotlib and warms it up (:func:`dancempc.plots.warm_up`), forks ``lanes - 1`` more
    drawing processes and waits. Use it as a context manager, or call :meth:`close`.

    Parameters
    ----------
    lanes
        Figures drawn at the same time (processes), >= 1.
    """

    def __init__(self, lanes: int) -> None:
        if lanes < 1:
            raise ValueError(f"lanes must be >= 1, got {lanes}")
        pipes = [Pipe() for _ in range(lanes)]
        self._conns: list[Connection] = [mine for mine, _ in pipes]
        self._pids: list[int] = []
        self._lane_pids: list[int] | None = None  # every lane's, once the process said ready
        self._done = False
        pid = os.fork()
        if pid == 0:  # the figure process: it never returns from here
            code = 1
            try:
                for mine, _ in pipes:
                    mine.close()
                code = _figure_process([theirs for _, theirs in pipes])
            finally:
                os._exit(code)
        self._pids.append(pid)
        for _, theirs in pipes:
            theirs.close()

    def __enter__(self) -> FigureProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _ready(self) -> list[int]:
        """Wait until the process has imported matplotlib and forked its lanes; their pids."""
        if self._lane_pids is None:
            try:
                kind, pids = self._conns[0].recv()
            except EOFError:
                raise DanceMpcError("the figure process ended before it drew anything") from None
            assert kind == "ready", kind
            self._lane_pids = [self._pids[0], *pids]
        return self._lane_pids

    def draw(
        self, runs: Mapping[str, FigureRun], groups: Sequence[Sequence[str]], out_dir: Path
    ) -> dict[str, Path]:
        """Draw and save the comparison figures ``groups`` (one group per lane) in ``out_dir``.

        Returns the saved path of each figure name. An exception raised while drawing is raised
        here (a new :class:`~dancempc.errors.DanceMpcError` if it does not pickle).
        """
        if self._done:
            raise RuntimeError("a FigureProcess draws once")
        if len(groups) > len(self._conns):
            raise ValueError(f"{len(groups)} groups for {len(self._conns)} lanes")
        self._ready()
        self._done = True
        payload = pickle.dumps(dict(runs), protocol=pickle.HIGHEST_PROTOCOL)
        busy = []
        for conn, names in zip(self._conns, groups, strict=False):
            conn.send((payload, list(names), str(out_dir)))
            busy.append(conn)
        for conn in self._conns[len(busy) :]:
            conn.close()  # an idle lane ends at once
        paths: dict[str, Path] = {}
        for conn in busy:
            try:
                kind, value = conn.recv()
            except EOFError:
                raise DanceMpcError("a figure process ended before it saved its figures") from None
            if kind == "error":
                raise value
            paths.update({name: Path(p) for name, p in value.items()})
        return paths

    def close(self) -> None:
        """Kill every lane that still runs, wait until all are gone and release them."""
        if not self._pids:
            return
        if self._lane_pids is None and self._conns[0].poll(0):
            try:  # a lane forked already but not yet known: learn its pid to kill it too
                self._ready()
            except DanceMpcError:
                pass
        known = self._lane_pids or self._pids[:1]
        for pid in known:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for conn in self._conns[len(known) :]:
            conn.close()  # a lane not heard of had no job: at EOF it ends by itself
        os.waitpid(self._pids[0], 0)
        # The other lanes are the first one's children: each is gone once its end of its pipe
        # is closed (EOF here).
        for conn in self._conns:
            if not conn.closed:
                try:
                    while conn.poll(10.0):
                        conn.recv_bytes()
                except (EOFError, OSError):
                    pass
                conn.close()
        self._pids = []


def _figure_process(conns: list[Connection]) -> int:
    """The first lane: import matplotlib, fork the other lanes, draw this lane's job."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the caller handles Ctrl-C and kills the lanes
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from threadpoolctl import threadpool_limits

    from dancempc import plots

    # One BLAS thread, as in the caller's runs: idle OpenBLAS threads spin on the cores that
    # the runs share (and no figure changes: OpenBLAS splits no sum among its threads).
    threadpool_limits(limits=1, user_api="blas")
    plots.warm_up()
    # matplotlib's objects out of the collector's sight: the drawing's collections traverse
    # only what it makes (and the lanes forked next share these pages untouched).
    gc.freeze()
    pids = []
    for i, conn in enumerate(conns[1:], start=1):
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                for j, other in enumerate(conns):
                    if j != i:
                        other.close()
                code = _serve(conn)
            finally:
                os._exit(code)
        pids.append(pid)
        conn.close()
    conns[0].send(("ready", pids))
    code = _serve(conns[0])
    for pid in pids:
        os.waitpid(pid, 0)
    return code


def _serve(conn: Connection) -> int:
    """Draw one job received on ``conn`` and send back the saved paths (or the error)."""
    try:
        payload, names, out_dir = conn.recv()
    except EOFError:  # no job: the caller is done (or gone)
        return 0
    from dancempc import plots

    try:
        runs = pickle.loads(payload)
        saved = plots.save_figures(plots.comparison_figures(runs, names), out_dir)
        conn.send(("ok", {name: str(path) for name, path in zip(names, saved, strict=True)}))
    except Exception as error:  # noqa: BLE001 - any drawing error goes back to the caller
        message: Any = error
        try:
            pickle.loads(pickle.dumps(error))
        except Exception:  # noqa: BLE001
            message = DanceMpcError("".join(traceback.format_exception(error)))
        conn.send(("error", message))
        return 1
    return 0
