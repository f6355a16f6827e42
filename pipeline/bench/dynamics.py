"""Benchmark: the dynamics sweep (crank torque and pin loads, :mod:`pipeline.dynamics`) on the
notes' crank-rocker with a 1 kg payload at 60 rpm, gravity on.

Lines:

* **virtual-work agreement**: ``max |τ_MuJoCo − τ_virtual work| / peak |τ|`` over every step of the
  sweep (target ≤ 1 %), next to the 1 % bar; the virtual-work torque is the analytic inverse dynamics
  of :func:`pipeline.dynamics.virtual_work_torque` at the simulated crank angles.
* **dynamics sweep vs kinematic sweep**: :func:`pipeline.dynamics.simulate_dynamics` (model, lead-in,
  sweep, readout) against :func:`pipeline.simulate.simulate` (the verification's kinematic sweep,
  2000 steps); target ≤ 2× (ratio = kinematic / dynamics ≥ 0.5).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import BenchLine, best_time

#: The crank-rocker of the sim benchmark (a=.1, b=.35, c=.3, d=.3, metres) and its targets.
FOURBAR_JSON = {"ground": [[0.0, 0.0], [0.3, 0.0]], "coupler": [[0.02, -0.01], [0.36, 0.05]],
                "crank": 0.1, "follower": 0.3}
TARGET_ANGLES = (0.3, 1.4, 2.9, 4.4, 5.6)
DYNAMICS = {"rpm": 60, "payload": {"mass": 1.0, "center": [0.1, 0.05], "inertia": 0.001}}
#: The agreement the issue asks for.
AGREEMENT_BAR = 0.01
#: The time bar: the dynamics sweep within this multiple of the kinematic sweep.
TIME_BAR = 2.0


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    from ..closest import closest_poses
    from ..dynamics import simulate_dynamics
    from ..fourbar import FourBar, configuration
    from ..simulate import simulate
    from ..task import task_from_json

    say = progress or (lambda _s: None)
    repeats = 2 if quick else 5
    fb = FourBar.from_json(FOURBAR_JSON)
    poses = configuration(fb, np.array(TARGET_ANGLES), 1.0).pose
    task = task_from_json({"poses": poses.tolist(), "units": "m", "ordered": True, "dynamics": DYNAMICS})
    cp = closest_poses(fb, task.poses, task.metric)
    results = []

    def dyn() -> None:
        results.append(simulate_dynamics(fb, task.dynamics, cp, ordered=True))

    say(f"dynamics sweep × {repeats}")
    t_dyn = best_time(dyn, repeats)
    say(f"kinematic sweep × {repeats}")
    t_kin = best_time(lambda: simulate(fb, float(cp.crank_angle[0]), 1.0), repeats)
    r = results[-1]
    assert r is not None
    rel = float(np.max(np.abs(r.torque - r.virtual_work)) / np.max(np.abs(r.torque)))
    return [
        BenchLine("dynamics virtual-work agreement", "max |Δτ| / peak", rel, AGREEMENT_BAR, "the 1 % bar",
                  f"{r.steps} steps, peak torque {np.max(np.abs(r.torque)):.4g} N·m, status {r.status}"),
        BenchLine("dynamics sweep", "ms", t_dyn * 1e3, t_kin * 1e3, "kinematic sweep (simulate, 2000 steps)",
                  f"target ≤ {TIME_BAR:g}× the kinematic sweep (ratio ≥ {1 / TIME_BAR:g})"),
    ]
