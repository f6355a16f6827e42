"""A simulated (or analytic) trajectory of a four-bar: the record the simulation produces and the
MCAP log writes. Plain arrays, one row per recorded step."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .se2 import Array

#: Body (frame) names, in the order of ``body_pos`` / ``body_quat``.
BODIES = ("crank", "coupler", "follower")
#: Joint names, in the order of ``joint_angles``.
JOINTS = ("crank", "coupler", "follower")
#: The four pins, in the order of a dynamics sweep's pin forces (``DynamicsResult.pin_forces``) and of
#: their log and summary.
PINS = ("A0", "A", "B", "B0")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Per step ``k`` (``T`` steps):

    ``time (T,)`` s; ``crank_angle (T,)`` rad (absolute); ``joint_angles (T, 3)`` rad (crank absolute,
    coupler relative to the crank, follower absolute); ``coupler_pose (T, 3)`` (x, y, θ) of the
    coupler frame of the task; ``gap (T,)`` loop-closure gap (length units); ``body_pos (T, 3, 3)`` and
    ``body_quat (T, 3, 4)`` (w, x, y, z, MuJoCo order) of the bodies in ``BODIES``, world frame;
    ``timestep`` s; ``warnings`` name → count; ``info`` free-form settings.
    """

    time: Array
    crank_angle: Array
    joint_angles: Array
    coupler_pose: Array
    gap: Array
    body_pos: Array
    body_quat: Array
    timestep: float
    warnings: dict[str, int] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(len(self.time))

    @property
    def max_gap(self) -> float:
        return float(np.max(self.gap)) if len(self.gap) else 0.0
