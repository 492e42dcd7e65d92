"""The corrector modes: the one place their names are spelled (no heavy imports, for the CLI)."""

from __future__ import annotations

import typing
from typing import Literal

__all__ = ["MODES", "MODE_SPECIFIC", "CorrectorMode", "reads"]

CorrectorMode = Literal["paper", "paper_feedback", "mpc"]
"""``paper``: eqs. (8), (14), (15), open loop, as published. ``paper_feedback``: eq. (15)'s offset
(kept for ever, no preview) tracked by the MPC's closed-loop tracker under the same limits and
supervisor: the ablation that separates "offset vs MPC" from "open vs closed loop". ``mpc``: the
receding-horizon corrector."""

MODES: tuple[str, ...] = typing.get_args(CorrectorMode)
"""Every mode, baseline first."""

MODE_SPECIFIC: tuple[str, ...] = ("corrector", "solver")
"""Config sections whose keys only some modes read; every other section (intent, estimator,
safety, ...) is shared by every mode."""

_READS: dict[str, tuple[str, ...]] = {
    "paper": ("corrector.paper",),
    "paper_feedback": ("corrector.paper.k1", "corrector.mpc", "solver"),
    "mpc": ("corrector.mpc", "solver"),
}
_IGNORES: dict[str, tuple[str, ...]] = {
    # paper_feedback takes k1 from the paper's section and keeps its offset for ever
    "paper_feedback": ("corrector.mpc.k1", "corrector.mpc.recovery_time_constant_s"),
}


def _under(key: str, prefix: str) -> bool:
    return key == prefix or key.startswith(prefix + ".")


def reads(mode: str, key: str) -> bool:
    """Whether corrector mode ``mode`` uses the dotted config key ``key``.

    Keys outside :data:`MODE_SPECIFIC` (the intent chain, the estimator, safety, ...) are read
    by every mode. ``corrector.mode`` itself is not a key a mode reads: it chooses the mode.

    Raises
    ------
    ValueError
        If ``mode`` is not one of :data:`MODES`.
    """
    if mode not in _READS:
        raise ValueError(f"unknown corrector mode {mode!r}: one of {', '.join(MODES)}")
    if not any(_under(key, section) for section in MODE_SPECIFIC):
        return True
    if any(_under(key, p) for p in _IGNORES.get(mode, ())):
        return False
    return any(_under(key, p) for p in _READS[mode])
