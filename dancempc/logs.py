"""Recorded IMU logs: CSV with a header, or the BROAD HDF5 layout, read in bounded-memory chunks.

CSV
---
A header line names the columns; by default ``t_s, gyr_x, gyr_y, gyr_z, acc_x, acc_y, acc_z`` in
s, rad/s and m/s^2 (other columns are ignored, their order is free). :class:`CsvColumns` maps other
names and units (gyro in deg/s, specific force in g, time in ms). ``.csv.gz`` is read through gzip.
Values may be ``nan`` (the estimators flag and bridge them); a row with the wrong number of fields,
a value that is not a number, a timestamp that is not finite, or a timestamp smaller than the one
before raises :class:`~dancempc.errors.LogFormatError` naming the file and line (1 = the header).

BROAD HDF5
----------
The layout of the BROAD benchmark (D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A
Benchmark for Robust Inertial Orientation Estimation", Data 6(7):72, 2021; CC BY 4.0,
https://github.com/dlaidig/broad): datasets ``imu_gyr`` (N, 3) [rad/s], ``imu_acc`` (N, 3)
[m/s^2], attribute ``sampling_rate`` [Hz] and no time vector (``t = k / sampling_rate``); for
validation also ``opt_quat`` (N, 4) ``[w, x, y, z]`` (sensor -> ENU) and ``movement`` (N,).
"""

from __future__ import annotations

import gzip
import io
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from dancempc.errors import LogFormatError

__all__ = [
    "BroadReference",
    "CsvColumns",
    "ImuLog",
    "ImuLogChunk",
    "open_log",
    "read_broad_reference",
    "read_log",
]

logger = logging.getLogger(__name__)

G_MPS2 = 9.80665
"""Standard gravity, for logs that give specific force in g [m/s^2]."""
DEFAULT_CHUNK_SAMPLES = 65536
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_GYRO_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180.0}
_ACC_UNITS = {"m/s^2": 1.0, "m/s2": 1.0, "g": G_MPS2}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


@dataclass(frozen=True)
class CsvColumns:
    """Which CSV columns hold time, gyro and specific force, and in which units.

    Attributes
    ----------
    t
        Name of the time column.
    gyro
        Names of the gyro x, y, z columns.
    acc
        Names of the accelerometer x, y, z columns.
    time_unit
        ``"s"``, ``"ms"`` or ``"us"``.
    gyro_unit
        ``"rad/s"`` or ``"deg/s"``.
    acc_unit
        ``"m/s^2"`` or ``"g"`` (9.80665 m/s^2).
    delimiter
        Field separator.
    """

    t: str = "t_s"
    gyro: tuple[str, str, str] = ("gyr_x", "gyr_y", "gyr_z")
    acc: tuple[str, str, str] = ("acc_x", "acc_y", "acc_z")
    time_unit: Literal["s", "ms", "us"] = "s"
    gyro_unit: Literal["rad/s", "deg/s"] = "rad/s"
    acc_unit: Literal["m/s^2", "m/s2", "g"] = "m/s^2"
    delimiter: str = ","

    def __post_init__(self) -> None:
        if self.time_unit not in _TIME_UNITS:
            raise ValueError(
                f"time_unit must be one of {sorted(_TIME_UNITS)}, got {self.time_unit!r}"
            )
        if self.gyro_unit not in _GYRO_UNITS:
            raise ValueError(
                f"gyro_unit must be one of {sorted(_GYRO_UNITS)}, got {self.gyro_unit!r}"
            )
        if self.acc_unit not in _ACC_UNITS:
            raise ValueError(f"acc_unit must be one of {sorted(_ACC_UNITS)}, got {self.acc_unit!r}")
        if len(self.gyro) != 3 or len(self.acc) != 3:
            raise ValueError("gyro and acc need three column names each (x, y, z)")

    @property
    def names(self) -> list[str]:
        """The seven column names in the order t, gyro x/y/z, acc x/y/z."""
        return [self.t, *self.gyro, *self.acc]


@dataclass(frozen=True)
class ImuLogChunk:
    """Consecutive samples of a log, SI units.

    Attributes
    ----------
    t_s
        Timestamps (n,) [s].
    gyro_radps
        Angular rate (n, 3) [rad/s].
    acc_mps2
        Specific force (n, 3) [m/s^2].
    start
        Index of the first sample in the log.
    """

    t_s: np.ndarray
    gyro_radps: np.ndarray
    acc_mps2: np.ndarray
    start: int = 0

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class BroadReference:
    """BROAD ground truth: optical orientation and the movement mask.

    Attributes
    ----------
    quat_wxyz
        Orientation sensor -> ENU (N, 4), scalar first; NaN where motion capture was missing.
    movement
        True in the movement phase (N,); BROAD evaluates errors on these samples only.
    sampling_rate_hz
        Sample rate [Hz].
    """

    quat_wxyz: np.ndarray
    movement: np.ndarray
    sampling_rate_hz: float


@dataclass
class ImuLog:
    """An opened log; iterate :meth:`chunks` to stream it.

    Use :func:`open_log` to create one.
    """

    path: Path
    format: Literal["csv", "broad"]
    columns: CsvColumns = field(default_factory=CsvColumns)
    n_samples: int | None = None
    """Number of samples, if known without reading the file (BROAD)."""
    sampling_rate_hz: float | None = None
    """The nominal rate if the file states it (BROAD), else None."""

    def chunks(self, chunk_samples: int = DEFAULT_CHUNK_SAMPLES) -> Iterator[ImuLogChunk]:
        """Yield the log in chunks of at most ``chunk_samples`` samples.

        Raises
        ------
        LogFormatError
            On a malformed row or non-monotonic timestamps (naming the line).
        """
        if chunk_samples < 1:
            raise ValueError(f"chunk_samples must be >= 1, got {chunk_samples}")
        if self.format == "broad":
            yield from _broad_chunks(self.path, chunk_samples)
        else:
            yield from _csv_chunks(self.path, self.columns, chunk_samples)

    def nominal_period_s(self) -> float:
        """The nominal sample period [s]: from the file's rate, else the median of the first dt.

        Raises
        ------
        LogFormatError
            If the log has fewer than two samples or no positive interval.
        """
        if self.sampling_rate_hz:
            return 1.0 / self.sampling_rate_hz
        t = next(iter(self.chunks(1001)), None)
        if t is None or len(t) < 2:
            raise LogFormatError(str(self.path), None, "fewer than two samples")
        dt = np.diff(t.t_s)
        dt = dt[np.isfinite(dt) & (dt > 0.0)]
        if dt.size == 0:
            raise LogFormatError(str(self.path), None, "no positive interval between timestamps")
        return float(np.median(dt))


def open_log(path: str | Path, columns: CsvColumns | None = None) -> ImuLog:
    """Open a CSV or BROAD HDF5 log (detected from the file's first bytes).

    Raises
    ------
    LogFormatError
        If the file is missing, or is not a readable CSV with the needed columns or BROAD file.
    """
    path = Path(path)
    if not path.is_file():
        raise LogFormatError(str(path), None, "no such file")
    with path.open("rb") as handle:
        magic = handle.read(8)
    if magic == _HDF5_SIGNATURE:
        rate, n = _broad_header(path)
        return ImuLog(path, "broad", n_samples=n, sampling_rate_hz=rate)
    log = ImuLog(path, "csv", columns=columns or CsvColumns())
    with _open_text(path) as handle:
        _csv_header(path, handle, log.columns)
    return log


def read_log(
    path: str | Path, columns: CsvColumns | None = None, max_samples: int | None = None
) -> ImuLogChunk:
    """Read a whole log (or its first ``max_samples``) into memory as one chunk."""
    log = open_log(path, columns)
    parts: list[ImuLogChunk] = []
    total = 0
    for chunk in log.chunks():
        parts.append(chunk)
        total += len(chunk)
        if max_samples is not None and total >= max_samples:
            break
    if not parts:
        return ImuLogChunk(np.empty(0), np.empty((0, 3)), np.empty((0, 3)))
    t = np.concatenate([p.t_s for p in parts])
    g = np.concatenate([p.gyro_radps for p in parts])
    a = np.concatenate([p.acc_mps2 for p in parts])
    if max_samples is not None:
        t, g, a = t[:max_samples], g[:max_samples], a[:max_samples]
    return ImuLogChunk(t, g, a, 0)


def read_broad_reference(path: str | Path) -> BroadReference:
    """Read BROAD's optical ground truth and movement mask (for validation).

    Raises
    ------
    LogFormatError
        If the file lacks ``opt_quat`` (N, 4) or ``movement`` (N,).
    """
    import h5py

    path = Path(path)
    rate, n = _broad_header(path)
    try:
        with h5py.File(path, "r") as f:
            quat = np.asarray(f["opt_quat"][:], dtype=float)
            movement = np.asarray(f["movement"][:], dtype=bool).reshape(-1)
    except KeyError as error:
        raise LogFormatError(str(path), None, f"BROAD file without {error}") from None
    if quat.shape != (n, 4) or movement.shape != (n,):
        raise LogFormatError(
            str(path), None, f"opt_quat {quat.shape} / movement {movement.shape} do not match N={n}"
        )
    return BroadReference(quat, movement, rate)


# ---------------------------------------------------------------------------------- BROAD


def _broad_header(path: Path) -> tuple[float, int]:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("imu_gyr", "imu_acc") if k not in f]
            if missing:
                raise LogFormatError(str(path), None, f"HDF5 file without dataset(s) {missing}")
            for key in ("imu_gyr", "imu_acc"):
                item = f[key]
                if not isinstance(item, h5py.Dataset):
                    raise LogFormatError(
                        str(path), None, f"{key} is a {type(item).__name__}, not a dataset"
                    )
                if item.dtype.kind not in "iuf":
                    raise LogFormatError(
                        str(path), None, f"{key} holds {item.dtype}, not real numbers"
                    )
                if item.ndim != 2:
                    raise LogFormatError(str(path), None, f"{key} {item.shape} must be (N, 3)")
            n = int(f["imu_gyr"].shape[0])
            if f["imu_gyr"].shape != (n, 3) or f["imu_acc"].shape != (n, 3):
                raise LogFormatError(
                    str(path),
                    None,
                    f"imu_gyr {f['imu_gyr'].shape} and imu_acc {f['imu_acc'].shape} must be (N, 3)",
                )
            rate = _sampling_rate(path, f.attrs.get("sampling_rate"))
    except OSError as error:
        raise LogFormatError(str(path), None, f"unreadable HDF5 file: {error}") from None
    return rate, n


def _sampling_rate(path: Path, value: Any) -> float:
    """The ``sampling_rate`` attribute as a positive finite number [Hz] (a scalar or [x])."""
    array = np.asarray(value) if value is not None else np.empty(0)
    if array.size != 1 or array.dtype.kind not in "iuf":
        shown = repr(value)[:60]
        raise LogFormatError(
            str(path), None, f"attribute sampling_rate is {shown}: one number > 0 [Hz] is needed"
        )
    rate = float(array.reshape(-1)[0])
    if not (math.isfinite(rate) and rate > 0.0):
        raise LogFormatError(
            str(path), None, f"attribute sampling_rate is {rate}: one number > 0 [Hz] is needed"
        )
    return rate


def _broad_chunks(path: Path, chunk_samples: int) -> Iterator[ImuLogChunk]:
    import h5py

    rate, n = _broad_header(path)
    # BROAD stores each dataset as one gzip chunk: a chunk cache larger than it avoids
    # decompressing the whole dataset again for every slice (memory stays bounded by the cache).
    with h5py.File(path, "r", rdcc_nbytes=64 * 2**20) as f:
        gyr, acc = f["imu_gyr"], f["imu_acc"]
        for start in range(0, n, chunk_samples):
            stop = min(n, start + chunk_samples)
            t = np.arange(start, stop, dtype=float) / rate
            yield ImuLogChunk(
                t,
                np.asarray(gyr[start:stop], dtype=float),
                np.asarray(acc[start:stop], dtype=float),
                start,
            )


# ------------------------------------------------------------------------------------ CSV


def _open_text(path: Path) -> IO[str]:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return path.open("r", encoding="utf-8", newline="")


def _csv_header(path: Path, handle: IO[str], columns: CsvColumns) -> list[int]:
    """Read the header line; return the indices of the seven needed columns."""
    try:
        header = handle.readline()
    except (UnicodeDecodeError, OSError, EOFError) as error:
        raise LogFormatError(str(path), 1, f"not a text CSV file: {error}") from None
    if not header.strip():
        raise LogFormatError(str(path), 1, "empty file: a header line naming the columns is needed")
    names = [name.strip() for name in header.strip().split(columns.delimiter)]
    missing = [name for name in columns.names if name not in names]
    if missing:
        raise LogFormatError(str(path), 1, f"header lacks column(s) {missing}; it has {names[:12]}")
    return [names.index(name) for name in columns.names]


def _csv_chunks(path: Path, columns: CsvColumns, chunk_samples: int) -> Iterator[ImuLogChunk]:
    t_scale = _TIME_UNITS[columns.time_unit]
    g_scale = _GYRO_UNITS[columns.gyro_unit]
    a_scale = _ACC_UNITS[columns.acc_unit]
    with _open_text(path) as handle:
        index = _csv_header(path, handle, columns)
        n_fields: int | None = None
        line_no = 1  # the header
        start = 0
        t_last = -math.inf
        while True:
            try:
                lines = [line for _, line in zip(range(chunk_samples), handle, strict=False)]
            except (UnicodeDecodeError, OSError, EOFError) as error:
                raise LogFormatError(str(path), line_no + 1, f"unreadable: {error}") from None
            if not lines:
                return
            first_line = line_no + 1
            line_no += len(lines)
            values, rows, n_fields = _parse_lines(
                path, lines, first_line, index, columns.delimiter, n_fields
            )
            if values.shape[0] == 0:
                continue
            t = values[:, 0] * t_scale
            bad_t = ~np.isfinite(t)
            if bad_t.any():
                k = int(np.flatnonzero(bad_t)[0])
                raise LogFormatError(
                    str(path), first_line + rows[k], f"timestamp {float(t[k])} is not finite"
                )
            steps = np.diff(np.concatenate([[t_last], t]))
            back = steps < 0.0
            if back.any():
                k = int(np.flatnonzero(back)[0])
                prev = t[k - 1] if k else t_last
                raise LogFormatError(
                    str(path),
                    first_line + rows[k],
                    f"timestamps not monotonic: {float(t[k]):.9g} s after {float(prev):.9g} s",
                )
            t_last = float(t[-1])
            yield ImuLogChunk(t, values[:, 1:4] * g_scale, values[:, 4:7] * a_scale, start)
            start += values.shape[0]


def _parse_lines(
    path: Path,
    lines: list[str],
    first_line: int,
    index: list[int],
    delimiter: str,
    n_fields: int | None,
) -> tuple[np.ndarray, list[int], int | None]:
    """Parse CSV lines into an (n, 7) float array, the rows' offsets in ``lines``, the width.

    Blank lines are skipped.
    """
    rows = [k for k, line in enumerate(lines) if not line.isspace() and line]
    if n_fields is None and rows:
        n_fields = lines[rows[0]].count(delimiter) + 1
    counts = [lines[k].count(delimiter) + 1 for k in rows]
    if all(c == n_fields for c in counts):
        try:  # fast path: numpy's C parser
            values = np.loadtxt(
                [lines[k] for k in rows], delimiter=delimiter, usecols=index, ndmin=2, dtype=float
            )
            return values.reshape(len(rows), 7), rows, n_fields
        except ValueError:
            pass  # find the offending line below
    rows = []
    usable = [(k, line) for k, line in enumerate(lines) if line.strip()]
    out = np.empty((len(usable), 7))
    for r, (k, line) in enumerate(usable):
        fields = line.rstrip("\r\n").split(delimiter)
        if n_fields is None:
            n_fields = len(fields)
        if len(fields) != n_fields:
            raise LogFormatError(
                str(path), first_line + k, f"{len(fields)} fields, expected {n_fields}"
            )
        try:
            out[r] = [float(fields[i]) for i in index]
        except (ValueError, IndexError):
            bad = next(
                (fields[i] for i in index if i >= len(fields) or not _is_float(fields[i])), ""
            )
            raise LogFormatError(
                str(path), first_line + k, f"value {bad.strip()!r} is not a number"
            ) from None
        rows.append(k)
    return out, rows, n_fields


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
