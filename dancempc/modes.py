"""The corrector modes: the one place their names are spelled (no heavy imports, for the CLI)."""

from __future__ import annotations

import typing
from typing import Literal

__all__ = ["MODES", "CorrectorMode"]

CorrectorMode = Literal["paper", "paper_feedback", "mpc"]
"""``paper``: eqs. (8), (14), (15), open loop, as published. ``paper_feedback``: eq. (15)'s offset
(kept for ever, no preview) tracked by the MPC's closed-loop tracker under the same limits and
supervisor: the ablation that separates "offset vs MPC" from "open vs closed loop". ``mpc``: the
receding-horizon corrector."""

MODES: tuple[str, ...] = typing.get_args(CorrectorMode)
"""Every mode, baseline first."""
