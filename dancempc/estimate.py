"""Attitude from a recorded IMU log: ``dancempc estimate LOG`` and BROAD's error metrics.

:func:`run_estimate` streams a log (CSV or BROAD HDF5, see :mod:`dancempc.logs`) through the
paper's estimator or VQF (the default, :mod:`dancempc.vqf_estimator`) in chunks (bounded memory),
writes
``t_s, roll_rad, pitch_rad, twist_rad, flags`` as CSV and a figure. ``flags`` is the integer value
of :class:`~dancempc.estimation.EstimateFlag` (1 dropped, 2 NaN, 4 saturated, 8 gated, 16 reset,
32 rejected).

:func:`broad_errors_deg` implements the error metrics exactly as BROAD defines them (Laidig et
al., Data 6(7):72, 2021): ``q_err = q_est (x) q_ref^-1`` in the earth frame; total error
``2 acos(|w|)``, heading error ``2 atan(|z / w|)``, inclination error ``2 acos(sqrt(w^2 + z^2))``;
RMSE over the ``movement`` samples that have a ground truth (BROAD has motion-capture gaps during
movement in some trials: those samples are skipped), in degrees. The inclination error does not
depend on the estimate's heading (a rotation about the earth's vertical), so no heading offset
needs removing for it; :func:`broad_rmse_deg` also reports the heading and total errors after
removing the mean heading offset (for a 6D estimator whose heading is arbitrary).
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dancempc import rundir
from dancempc.config import EstimatorConfig, read_yaml
from dancempc.errors import ConfigError, DanceMpcError, OutputError
from dancempc.estimation import AttitudeEstimator, EstimateFlag
from dancempc.logs import DEFAULT_CHUNK_SAMPLES, CsvColumns, open_log
from dancempc.vqf_estimator import VqfEstimator

__all__ = [
    "ESTIMATOR_KINDS",
    "EstimateResult",
    "broad_errors_deg",
    "broad_rmse_deg",
    "load_estimator_config",
    "make_estimator",
    "quaternion_from_euler",
    "quaternion_multiply",
    "run_estimate",
]

logger = logging.getLogger(__name__)

EstimatorKind = Literal["paper", "vqf"]
ESTIMATOR_KINDS: tuple[str, ...] = ("vqf", "paper")
"""The estimators ``make_estimator`` builds (the first is the default of ``dancempc estimate``)."""
_FIGURE_POINTS = 20000


@dataclass(frozen=True)
class EstimateResult:
    """What :func:`run_estimate` did.

    Attributes
    ----------
    out_path
        The angles CSV.
    figure_path
        The PNG figure, or None.
    n_samples
        Samples processed.
    flag_counts
        Number of samples with each flag set (by flag name).
    estimate_s
        Time spent in the estimator [s] (excluding reading and writing).
    total_s
        Wall time of the whole run [s].
    estimator
        Which estimator ran.
    """

    out_path: Path
    figure_path: Path | None
    n_samples: int
    flag_counts: dict[str, int] = field(default_factory=dict)
    estimate_s: float = 0.0
    total_s: float = 0.0
    estimator: str = "vqf"

    @property
    def samples_per_s(self) -> float:
        """Estimator throughput [samples/s]."""
        return self.n_samples / self.estimate_s if self.estimate_s > 0.0 else math.inf


def make_estimator(
    kind: EstimatorKind, config: EstimatorConfig, dt_s: float
) -> AttitudeEstimator | VqfEstimator:
    """The paper's (``"paper"``) or VQF (``"vqf"``) estimator; ``dt_s`` nominal [s]."""
    if kind == "paper":
        return AttitudeEstimator(config, dt_s)
    if kind == "vqf":
        return VqfEstimator(config, dt_s)
    raise DanceMpcError(f"estimator must be one of {list(ESTIMATOR_KINDS)}, got {kind!r}")


def load_estimator_config(path: str | Path | None) -> EstimatorConfig:
    """The ``estimator`` section from a YAML file: an experiment, or just that section.

    Raises
    ------
    ConfigError
        Naming the bad key, as :func:`dancempc.config.load` does.
    """
    if path is None:
        return EstimatorConfig.model_validate({})
    from pydantic import ValidationError

    from dancempc import config as cfg

    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError([("(top level)", type(data).__name__, "a mapping")], str(path))
    if "reference" in data:  # a whole experiment
        return cfg.load(path).estimator
    section = data.get("estimator", data)
    prefix = "estimator." if "estimator" in data else ""
    if "estimator" in data and set(data) != {"estimator"}:
        extra = sorted(set(data) - {"estimator"})
        raise ConfigError([(extra[0], data[extra[0]], "only an 'estimator' section")], str(path))
    try:
        return EstimatorConfig.model_validate(section or {})
    except ValidationError as error:
        problems = [(prefix + key, value, why) for key, value, why in cfg._problems(error)]
        raise ConfigError(problems, str(path)) from None


def run_estimate(
    log_path: str | Path,
    estimator: EstimatorKind | None = None,
    config_path: str | Path | None = None,
    out_path: str | Path | None = None,
    *,
    config: EstimatorConfig | None = None,
    columns: CsvColumns | None = None,
    figure: bool = True,
    chunk_samples: int = DEFAULT_CHUNK_SAMPLES,
    dt_s: float | None = None,
    force: bool = False,
) -> EstimateResult:
    """Stream a log through an estimator; write the angles CSV and a figure.

    Parameters
    ----------
    log_path
        CSV or BROAD HDF5 log.
    estimator
        ``"vqf"`` or ``"paper"``; default: the configuration's ``kind`` if the file sets it,
        else ``"vqf"``.
    config_path
        YAML with the estimator settings (an experiment file or an ``estimator`` section).
    out_path
        Angles CSV; default ``runs/estimate-<log name>-<UTC time>.angles.csv``. The figure is
        written next to it with the suffix ``.png``.
    config
        Estimator settings (instead of ``config_path``).
    columns
        CSV column names and units.
    figure
        Write the PNG figure.
    chunk_samples
        Samples per chunk (memory is proportional to it).
    dt_s
        Nominal sample period [s]; default: from the file (BROAD) or the first timestamps.
    force
        Replace an existing angles CSV or figure (never the log or the configuration).

    Raises
    ------
    LogFormatError
        If the log is malformed (the message names the line).
    ConfigError
        If the configuration is invalid.
    OutputError
        If an output path exists (without ``force``), is an input, a link or not writable.
    """
    start = time.perf_counter()
    if config is not None and config_path is not None:
        raise DanceMpcError("give either config or config_path, not both")
    out, figure_out = _check_outputs(log_path, config_path, out_path, figure, force)
    settings = config if config is not None else load_estimator_config(config_path)
    log = open_log(log_path, columns)
    period = log.nominal_period_s() if dt_s is None else float(dt_s)
    kind: EstimatorKind
    if estimator is not None:
        kind = estimator
    elif "kind" in settings.model_fields_set:
        kind = settings.kind
    else:
        kind = "vqf"
    est = make_estimator(kind, settings, period)
    out.parent.mkdir(parents=True, exist_ok=True)
    counts = dict.fromkeys([str(f.name) for f in EstimateFlag if f.value], 0)
    keep = _Decimator(_FIGURE_POINTS)
    n_total = 0
    estimate_s = 0.0
    tmp_name = rundir.temporary_path(out)
    try:
        with tmp_name.open("x", newline="") as handle:
            handle.write("t_s,roll_rad,pitch_rad,twist_rad,flags\n")
            for chunk in log.chunks(chunk_samples):
                t0 = time.perf_counter()
                angles, flags = est.estimate_flagged(chunk.t_s, chunk.gyro_radps, chunk.acc_mps2)
                estimate_s += time.perf_counter() - t0
                _write_rows(handle, chunk.t_s, angles, flags)
                for flag in EstimateFlag:
                    if flag.value:
                        counts[str(flag.name)] += int(np.count_nonzero(flags & flag.value))
                keep.add(chunk.t_s, angles, flags)
                n_total += len(chunk)
        os.replace(tmp_name, out)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    figure_path = None
    if figure_out is not None:
        figure_path = figure_out
        _figure(figure_path, keep, f"{Path(log_path).name}: {kind} estimator")
    logger.info("estimated %d samples of %s in %.3f s", n_total, log_path, estimate_s)
    return EstimateResult(
        out, figure_path, n_total, counts, estimate_s, time.perf_counter() - start, kind
    )


def _check_outputs(
    log_path: str | Path,
    config_path: str | Path | None,
    out_path: str | Path | None,
    figure: bool,
    force: bool,
) -> tuple[Path, Path | None]:
    """The angles CSV and figure paths, checked before any work (issue 15).

    Neither may be an input, a link or a directory, nor an existing file unless ``force``.
    """
    name = Path(log_path).name
    for suffix in (".gz", ".csv", ".hdf5", ".h5"):
        name = name.removesuffix(suffix)
    if out_path is None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        out = Path("runs") / f"estimate-{name}-{stamp}.angles.csv"
    else:
        out = Path(out_path)
    inputs = (log_path, config_path)
    rundir.check_output_file(out, inputs, force)
    if not figure:
        return out, None
    figure_path = out.with_suffix(".png")
    if figure_path == out:
        raise OutputError(str(out), "ends in .png, where the figure goes; give a .csv path")
    rundir.check_output_file(figure_path, inputs, force)
    return out, figure_path


def _write_rows(handle: Any, t: np.ndarray, angles: np.ndarray, flags: np.ndarray) -> None:
    """Write a chunk's rows: ``t_s`` exactly, the angles ``%.9g``, the flags as integers.

    The timestamps are written with ``repr`` (at a UNIX time ``%.9g`` kept whole seconds).
    """
    handle.writelines(
        f"{ti!r},{roll:.9g},{pitch:.9g},{twist:.9g},{flag}\n"
        for ti, (roll, pitch, twist), flag in zip(
            t.tolist(), angles.tolist(), flags.tolist(), strict=True
        )
    )


class _Decimator:
    """Keeps at most about ``limit`` evenly spaced samples of a stream of unknown length."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.stride = 1
        self._seen = 0
        self.t: list[np.ndarray] = []
        self.angles: list[np.ndarray] = []
        self.flags: list[np.ndarray] = []
        self._kept = 0

    def add(self, t: np.ndarray, angles: np.ndarray, flags: np.ndarray) -> None:
        first = (-self._seen) % self.stride
        idx = np.arange(first, t.shape[0], self.stride)
        self._seen += t.shape[0]
        self.t.append(t[idx])
        self.angles.append(angles[idx])
        self.flags.append(flags[idx])
        self._kept += idx.size
        if self._kept > 2 * self.limit:
            # halve: keep every other kept sample (still evenly spaced in the stream)
            # the kept samples sit at stream indices 0, s, 2s, ...: keep 0, 2s, 4s, ...
            t_all, a_all, f_all = self.arrays()
            self.t, self.angles, self.flags = [t_all[::2]], [a_all[::2]], [f_all[::2]]
            self._kept = self.t[0].shape[0]
            self.stride *= 2

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.t:
            return np.empty(0), np.empty((0, 3)), np.empty(0, dtype=np.int64)
        return np.concatenate(self.t), np.concatenate(self.angles), np.concatenate(self.flags)


def _figure(path: Path, kept: _Decimator, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, angles, flags = kept.arrays()
    # the estimate is finite by design; still, never let a bad value break the figure
    angles = np.where(np.isfinite(angles) & (np.abs(angles) < 1e6), angles, np.nan)
    flag_list = [f for f in EstimateFlag if f.value]
    fig, (ax, ax_flags) = plt.subplots(
        2, 1, figsize=(10, 6), sharex=True, gridspec_kw={"height_ratios": [4, 1]}
    )
    for k, label in enumerate(("roll", "pitch", "twist")):
        ax.plot(t, np.degrees(angles[:, k]), lw=0.8, label=label)
    ax.set_ylabel("angle [deg]")
    ax.set_title(title)
    ax.legend(loc="upper right")
    ax.grid(True, alpha=0.3)
    for bit, flag in enumerate(flag_list):
        mask = (flags & flag.value) != 0
        ax_flags.plot(t[mask], np.full(mask.sum(), bit), "|", ms=6, label=flag.name)
    ax_flags.set_yticks(range(len(flag_list)), [f.name or "" for f in flag_list])
    ax_flags.set_xlabel("time [s]")
    ax_flags.set_ylim(-0.5, len(flag_list) - 0.5)
    fig.tight_layout()
    tmp = rundir.temporary_path(path)
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- BROAD metric


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a (x) b`` of quaternions ``(..., 4)`` stored ``[w, x, y, z]``."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quaternion_from_euler(
    roll_rad: np.ndarray, pitch_rad: np.ndarray, yaw_rad: np.ndarray | None = None
) -> np.ndarray:
    """Quaternions ``[w, x, y, z]`` (N, 4) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (body -> earth)."""
    roll = np.asarray(roll_rad, dtype=float)
    pitch = np.asarray(pitch_rad, dtype=float)
    yaw = np.zeros_like(roll) if yaw_rad is None else np.asarray(yaw_rad, dtype=float)
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def broad_errors_deg(q_est_wxyz: np.ndarray, q_ref_wxyz: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample total, heading and inclination errors [deg] as BROAD defines them.

    Both orientations map sensor to earth coordinates, scalar first ``[w, x, y, z]`` (N, 4).
    ``q_err = q_est (x) q_ref^-1``; total ``2 acos(|w|)``, heading ``2 atan(|z / w|)``,
    inclination ``2 acos(sqrt(w^2 + z^2))``.
    """
    q_ref_inv = np.asarray(q_ref_wxyz, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])
    err = quaternion_multiply(np.asarray(q_est_wxyz, dtype=float), q_ref_inv)
    w = np.abs(err[:, 0])
    z = err[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        total = 2.0 * np.arccos(np.clip(w, -1.0, 1.0))
        heading = 2.0 * np.arctan(np.abs(z / w))
        inclination = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), -1.0, 1.0))
    return {
        "total": np.degrees(total),
        "heading": np.degrees(heading),
        "inclination": np.degrees(inclination),
    }


def broad_rmse_deg(
    roll_rad: np.ndarray,
    pitch_rad: np.ndarray,
    q_ref_wxyz: np.ndarray,
    movement: np.ndarray,
    yaw_rad: np.ndarray | None = None,
) -> dict[str, float]:
    """RMSE [deg] over ``movement`` samples of a roll/pitch(/yaw) estimate against BROAD's truth.

    The estimate is ``R = Rz(yaw) Ry(pitch) Rx(roll)``. ``inclination`` is BROAD's inclination
    RMSE (independent of the estimate's heading). ``heading`` and ``total`` are computed after
    removing the mean heading offset over the movement samples (a 6D estimator's heading is
    arbitrary). Movement samples whose reference is not finite (motion-capture gaps) are skipped.
    """
    q_est = quaternion_from_euler(roll_rad, pitch_rad, yaw_rad)
    ref = np.asarray(q_ref_wxyz, dtype=float)
    # BROAD's evaluation skips samples without ground truth (motion-capture gaps)
    movement = np.asarray(movement, dtype=bool) & np.all(np.isfinite(ref), axis=1)
    if not np.any(movement):
        raise DanceMpcError("no movement sample has a finite reference orientation")
    err = quaternion_multiply(q_est, ref * np.array([1.0, -1.0, -1.0, -1.0]))
    # heading offset: the mean of the error quaternions' heading, removed in the earth frame
    psi = 2.0 * np.arctan2(err[movement, 3], err[movement, 0])
    offset = math.atan2(float(np.mean(np.sin(psi))), float(np.mean(np.cos(psi))))
    q_off = np.array([math.cos(offset / 2), 0.0, 0.0, -math.sin(offset / 2)])
    corrected = quaternion_multiply(np.broadcast_to(q_off, q_est.shape), q_est)
    errors = broad_errors_deg(corrected[movement], ref[movement])
    return {key: float(np.sqrt(np.mean(value**2))) for key, value in errors.items()}


# ------------------------------------------------------------------------------------ CLI
