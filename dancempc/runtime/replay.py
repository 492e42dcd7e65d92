"""Recorded uplink streams: ``uplink.csv`` (what ``serve`` received) and ``replay:PATH``.

``uplink.csv``
--------------
``serve`` writes every packet it accepted, in arrival order, one row each, with the read it was
consumed in: ``tick`` is the control tick (0, 1, ...) or, for the calibration before music time 0,
``-B .. -1`` (one number per calibration read that returned packets). Columns
:data:`UPLINK_COLUMNS`; an ``I`` row fills ``gyr_*``/``acc_*``, an ``O`` row the odometry columns
(pose in ``odom``, twist and acceleration in the body frame); the others are empty. Numbers are
written with ``repr``, so the file reproduces the stream bit for bit. The last row, of kind
``end`` (its other cells empty), holds the last tick the run finished: a run whose last ticks
received nothing is replayed to its end, not to its last packet, and one interrupted inside a tick
not to that tick.

``replay:PATH``
---------------
- an ``uplink.csv``: each calibration read returns the next calibration batch, and tick ``k``
  returns exactly the packets the live run consumed at tick ``k``. Replaying a served run therefore
  gives the controller the same inputs in the same ticks, whatever the wall-clock timing was.
- any IMU log :func:`dancempc.logs.open_log` reads (CSV with ``t_s, gyr_*, acc_*``, BROAD HDF5):
  calibration reads return one control period of samples each; afterwards tick ``k`` returns the
  samples with ``t - t_start <= k dt`` (``t_start``: the last calibration sample; equal within
  the timestamps' rounding, so the ticks do not depend on where the log's clock starts), like the
  simulation. There is no odometry: ``base_state()`` is None and ``serve`` dead-reckons the base
  from its own commands.

Pacing (``--speed``) is the loop's business: what a read returns depends only on the read's index,
so real-time, faster and as-fast-as-possible replays give the same log.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from dancempc.errors import LogFormatError
from dancempc.runtime import wire
from dancempc.runtime.links import Uplink
from dancempc.types import ImuSample

__all__ = ["UPLINK_COLUMNS", "ReplaySource", "UplinkRecorder"]

log = logging.getLogger(__name__)

_IMU = ("gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z")
_ODOM = (
    "x_m", "y_m", "theta_rad",
    "vx_body_mps", "vy_body_mps", "omega_radps",
    "ax_body_mps2", "ay_body_mps2", "alpha_radps2",
)  # fmt: skip
UPLINK_COLUMNS: tuple[str, ...] = ("tick", "kind", "seq", "t_s", *_IMU, *_ODOM)
"""Columns of ``uplink.csv``."""


class UplinkRecorder:
    """Writes ``uplink.csv``: set :meth:`start_read` before each read, call with each packet."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._handle: IO[str] = self.path.open("w", newline="")
        self._writer = csv.writer(self._handle)
        self._writer.writerow(UPLINK_COLUMNS)
        self._tick: int | None = None
        self._calibration: list[list[wire.Packet]] = []
        self.rows = 0

    def start_read(self, tick: int | None) -> None:
        """The next packets belong to control tick ``tick`` (None: a calibration read)."""
        if tick is None:
            self._calibration.append([])
            return
        if self._calibration:
            batches = [b for b in self._calibration if b]
            for i, batch in enumerate(batches):
                for packet in batch:
                    self._write(i - len(batches), packet)
            self._calibration = []
        self._tick = tick

    def __call__(self, packet: wire.Packet) -> None:
        """Record one accepted packet."""
        if self._tick is None:
            if not self._calibration:
                self._calibration.append([])
            self._calibration[-1].append(packet)
        else:
            self._write(self._tick, packet)

    def _write(self, tick: int, packet: wire.Packet) -> None:
        values = [repr(float(v)) for v in packet.values()]
        if isinstance(packet, wire.ImuPacket):
            cells = values + [""] * len(_ODOM)
        else:
            cells = [""] * len(_IMU) + values
        self._writer.writerow([tick, packet.kind, packet.seq, repr(float(packet.t_s)), *cells])
        self.rows += 1

    def close(self, last_tick: int | None = None) -> None:
        """Flush any calibration batches still buffered, write the ``end`` row, close.

        ``last_tick``: the last tick the run finished (default: the last one read). A tick read
        but interrupted before its command gives no row, so a replay must not run it.
        """
        if self._calibration:
            self.start_read(0)
        if self._tick is not None:
            end = self._tick if last_tick is None else min(self._tick, last_tick)
            self._writer.writerow([end, _END, *[""] * (len(UPLINK_COLUMNS) - 2)])
        self._handle.close()


def _is_uplink_csv(path: Path) -> bool:
    try:
        with path.open("r", newline="") as handle:
            header = handle.readline().strip().split(",")
    except (OSError, UnicodeDecodeError):
        return False
    return header == list(UPLINK_COLUMNS)


_END = "end"
"""The kind of ``uplink.csv``'s last row: the last tick read."""


def _read_uplink(
    path: Path,
) -> tuple[list[list[wire.Packet]], dict[int, list[wire.Packet]], int | None]:
    """Calibration batches, each tick's packets, and the ``end`` row's tick (None: none)."""
    calibration: dict[int, list[wire.Packet]] = {}
    ticks: dict[int, list[wire.Packet]] = {}
    end: int | None = None
    with path.open("r", newline="") as handle:
        reader = csv.reader(handle)
        next(reader)
        for line, row in enumerate(reader, start=2):
            try:
                if len(row) != len(UPLINK_COLUMNS):
                    raise ValueError(f"{len(row)} fields, expected {len(UPLINK_COLUMNS)}")
                if row[1] == _END:
                    end = int(row[0])
                    continue
                if end is not None:
                    raise ValueError(f"a row after the {_END!r} row")
                tick, kind, seq, t_s = int(row[0]), row[1], int(row[2]), float(row[3])
                if kind == "I":
                    v = [float(x) for x in row[4:10]]
                    packet: wire.Packet = wire.ImuPacket(
                        seq, t_s, (v[0], v[1], v[2]), (v[3], v[4], v[5])
                    )
                elif kind == "O":
                    v = [float(x) for x in row[10:19]]
                    packet = wire.OdomPacket(
                        seq, t_s, (v[0], v[1], v[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8])
                    )
                else:
                    raise ValueError(f"kind {kind!r}, expected I, O or {_END}")
                if not math.isfinite(t_s):
                    raise ValueError(f"t_s {row[3]!r} is not finite")
            except ValueError as error:
                raise LogFormatError(str(path), line, str(error)) from None
            (calibration if tick < 0 else ticks).setdefault(tick, []).append(packet)
    return [calibration[k] for k in sorted(calibration)], ticks, end


class ReplaySource(Uplink):
    """``replay:PATH``: a recorded ``uplink.csv`` or an IMU log as an IMU source (module doc).

    Parameters
    ----------
    path
        The file.
    dt_s
        Control period [s] (for an IMU log: how its samples fall into ticks).
    """

    def __init__(self, path: str | Path, dt_s: float) -> None:
        super().__init__(_NoTransport(), f"replay:{path}")
        self.path = Path(path)
        self.dt_s = float(dt_s)
        self._tick: int | None = None
        self._started_t: float | None = None
        if not self.path.is_file():
            raise LogFormatError(str(self.path), None, "no such file")
        self.recorded = _is_uplink_csv(self.path)
        if self.recorded:
            self._calibration, self._ticks, end = _read_uplink(self.path)
            # the end row (a recording before it: the last tick with a packet)
            self.last_tick: int | None = end if end is not None else max(self._ticks, default=-1)
        else:
            from dancempc.logs import open_log

            self._log = open_log(self.path)
            self._per_read = max(1, int(round(self.dt_s / self._log.nominal_period_s())))
            self._samples = self._iter_log()
            self._pending: wire.ImuPacket | None = None
            self.last_tick = None
        self._seq = 0
        self.exhausted = False
        """True once a read found nothing left in the file."""

    def _iter_log(self) -> Iterator[wire.ImuPacket]:
        seq = 0
        for chunk in self._log.chunks():
            rows = zip(
                chunk.t_s.tolist(), chunk.gyro_radps.tolist(), chunk.acc_mps2.tolist(), strict=True
            )
            for t, g, a in rows:
                yield wire.ImuPacket(seq, float(t), (g[0], g[1], g[2]), (a[0], a[1], a[2]))
                seq += 1

    def start(self, tick: int | None) -> None:
        """The next read belongs to control tick ``tick`` (None: a calibration read)."""
        super().start(tick)
        if tick is None:
            return
        if self._tick is None and self.recorded and self._calibration:
            log.warning(
                "replay %s: %d recorded calibration batches were not used",
                self.path,
                len(self._calibration),
            )
        self._tick = tick

    def read(self, timeout_s: float) -> list[ImuSample]:
        """The next read's samples (module doc); ``timeout_s`` is ignored."""
        packets = self._next_packets()
        return self.consume([p for p in packets if self.stats.accept(p)])

    def _next_packets(self) -> list[wire.Packet]:
        if self.recorded:
            if self._tick is None:
                if not self._calibration:
                    self.exhausted = True
                    return []
                return self._calibration.pop(0)
            if self.last_tick is not None and self._tick > self.last_tick:
                self.exhausted = True
            return self._ticks.get(self._tick, [])
        out: list[wire.Packet] = []
        if self._tick is None:
            for _ in range(self._per_read):
                packet = self._take()
                if packet is None:
                    break
                out.append(packet)
                self._started_t = packet.t_s
            return out
        t0 = self._started_t if self._started_t is not None else 0.0
        limit = self._tick * self.dt_s
        while True:
            packet = self._take(peek=True)
            # a sample on the boundary belongs to the tick, within the rounding of t - t0: a few
            # units in the last place of the timestamps (2.4e-7 s at a UNIX time of 1.7e9 s)
            if packet is None or packet.t_s - t0 > limit + _tolerance(t0, packet.t_s):
                return out
            out.append(packet)
            self._pending = None

    def _take(self, peek: bool = False) -> wire.ImuPacket | None:
        if self._pending is None:
            self._pending = next(self._samples, None)
            if self._pending is None:
                self.exhausted = True
        packet = self._pending
        if not peek:
            self._pending = None
        return packet

    def close(self) -> None:
        """Nothing to release."""


def _tolerance(t0: float, t: float) -> float:
    """How far ``t - t0`` may exceed a tick boundary by rounding alone [s]."""
    return 1e-9 + 4.0 * math.ulp(max(abs(t0), abs(t)))


class _NoTransport:
    def receive(self, timeout_s: float) -> list[bytes]:
        return []

    def send(self, data: bytes) -> bool:
        return False

    def encode(self, packet: wire.Packet) -> bytes:
        return b""

    def decode(self, data: bytes) -> wire.Packet:
        raise wire.MalformedPacketError("kind", "a replay has no transport")

    def close(self) -> None:
        pass
