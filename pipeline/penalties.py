"""Penalty rows for the evolution (SPEC §5, seed paper §5, eq. (4)–(5)).

INTERFACE STUB (filled in by the defects work): the evolution appends the rows returned by
:func:`penalty_rows` to its least-squares system ``A ṡ ≈ b``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .closest import ClosestPoses
from .fourbar import FourBar
from .se2 import Array


@dataclass(frozen=True)
class PenaltySettings:
    """Which penalties are on, and their parameters (see :func:`PenaltySettings.from_json`)."""

    enabled: bool = True
    options: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def off() -> PenaltySettings:
        return PenaltySettings(enabled=False)

    @staticmethod
    def from_json(obj: dict[str, Any] | None) -> PenaltySettings:
        return PenaltySettings(enabled=True, options=dict(obj or {}))


@dataclass(frozen=True, eq=False)
class PenaltyRows:
    """Rows ``A ṡ ≈ b`` (``A (m, 10)``, ``b (m,)``) with a name per row, and the active names."""

    A: Array
    b: Array
    names: list[str]

    @staticmethod
    def empty() -> PenaltyRows:
        return PenaltyRows(np.zeros((0, 10)), np.zeros(0), [])


def penalty_rows(fourbar: FourBar, closest: ClosestPoses, settings: PenaltySettings,
                 scale: float) -> PenaltyRows:
    """The active penalty rows for ``fourbar`` at its closest poses (``scale``: the weight that
    makes a row comparable with the pose rows, which are in metric-distance units)."""
    return PenaltyRows.empty()


def feasible(fourbar: FourBar, closest: ClosestPoses, settings: PenaltySettings,
             ordered: bool) -> bool:
    """Whether a result meets every requirement the settings impose (no circuit, branch or order
    defect, transmission angle and crank type within bounds). Used to rank multi-start results."""
    return True
