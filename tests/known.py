"""Known four-bars of every Grashof type and poses sampled exactly from their motion (not a test
module; shared by the evolution, starts and synthesis tests)."""

from __future__ import annotations

import numpy as np

from pipeline.fourbar import FourBar, Grashof, configuration, grashof, loops
from pipeline.task import Task, task_from_json


def _fb(ground, a, b, crank, follower, shift=(1.0, 2.0), frame=(1.0, -0.5)) -> FourBar:
    """Ground pivots shifted in the world and moving pivots in a coupler frame whose origin is not a
    pivot, so nothing sits at a special place."""
    return FourBar(np.array(ground, float) + shift, np.array([a, b], float) - frame, crank, follower)


#: One four-bar of each type; lengths (ground, crank, coupler, follower) in the comments.
KNOWN = {
    Grashof.CRANK_ROCKER: _fb([[0, 0], [4, 0]], [0, 0], [3, 1.5], 1.0, 3.5),  # 4, 1, 3.35, 3.5
    Grashof.DOUBLE_CRANK: _fb([[0, 0], [1, 0.2]], [0, 0], [3, -1], 3.0, 3.5),  # 1.02, 3, 3.16, 3.5
    Grashof.DOUBLE_ROCKER: _fb([[0, 0], [4, 0]], [0, 0], [1.2, 0.4], 3.0, 3.5),  # 4, 3, 1.26, 3.5
    Grashof.ROCKER_CRANK: _fb([[0, 0], [4, 0]], [0, 0], [3, 1.5], 3.5, 1.0),  # 4, 3.5, 3.35, 1
    Grashof.NON_GRASHOF: _fb([[0, 0], [4, 0]], [0, 0], [2.5, 1.0], 2.2, 2.6),  # 4, 2.2, 2.69, 2.6
}
assert all(grashof(fb) == kind for kind, fb in KNOWN.items())


def sampled_poses(fb: FourBar, n: int, seed: int) -> np.ndarray:
    """``n`` poses ``(n, 3)`` at random places of the first circuit of ``fb``, one in each of ``n``
    equal parts of the loop parameter (so they spread along the circuit: five poses bunched on a
    short arc make a nearly degenerate task, close to a four-pose one with a family of solutions)."""
    rng = np.random.default_rng(seed)
    phi, sigma = loops(fb)[0].crank((np.arange(n) + rng.uniform(0.0, 1.0, n)) / n)
    cfg = configuration(fb, phi, sigma)
    assert np.all(cfg.valid)
    return cfg.pose


def dense_motion(fb: FourBar, n: int = 200) -> np.ndarray:
    """``n`` poses densely along the first circuit of ``fb``."""
    phi, sigma = loops(fb)[0].crank(np.arange(n) / n)
    return configuration(fb, phi, sigma).pose


def task_of(poses: np.ndarray, name: str = "known") -> Task:
    """A task (default metric) from poses in radians."""
    return task_from_json({"name": name, "poses": np.asarray(poses).tolist()})
