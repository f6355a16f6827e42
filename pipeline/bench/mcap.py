"""Benchmark: the cost of logging a step to MCAP, next to the cost of simulating it.

The project line is :func:`pipeline.recording.write_motion` (building the JSON messages, zstd chunks,
summary and index) per recorded step; the baseline is :func:`pipeline.simulate.simulate` (MuJoCo, the
same steps) per step, so ``ratio = simulate / write`` says how the log compares with the physics
(below 1: writing costs more than simulating). Also: bytes per step, and the cost of reading the file
back with ``fourbar inspect``'s salvage scan per step. Times are the minimum over repetitions.
"""

from __future__ import annotations

import importlib.util
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import BenchLine, best_time

#: A crank-rocker of the test suite's size.
FOURBAR_JSON = {"ground": [[0.0, 0.0], [4.0, 0.5]], "coupler": [[-0.5, 0.3], [2.5, 1.0]], "crank": 1.0,
                "follower": 3.5}
START_ANGLE = 0.3


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    from ..fourbar import FourBar, configuration
    from ..inspection import scan
    from ..recording import analytic_trajectory, write_motion
    from ..trajectory import Trajectory

    say = progress or (lambda _s: None)
    steps = 2000 if quick else 10000
    repeats = 1 if quick else 3
    fb = FourBar.from_json(FOURBAR_JSON)
    targets = configuration(fb, np.array([0.5, 2.0, 4.5]), 1.0).pose

    sim_us = None
    sim_name = ""
    note = ""
    if importlib.util.find_spec("pipeline.simulate") is not None:
        from ..mjcf import build_mjcf
        from ..simulate import simulate

        xml = build_mjcf(fb, START_ANGLE, 1.0)
        say(f"simulate {steps} steps × {repeats}")
        holder: dict[str, Trajectory] = {}

        def sim() -> None:
            holder["traj"] = simulate(fb, START_ANGLE, 1.0, steps=steps, xml=xml)

        sim_us = best_time(sim, repeats) / (steps + 1) * 1e6
        sim_name = "pipeline.simulate (MuJoCo) per step"
        traj: Trajectory = holder["traj"]
    else:  # no simulation layer: log the analytic motion; time bare mj_step on the generated model
        xml = None
        phi = START_ANGLE + np.linspace(0.0, 2.0 * np.pi, steps + 1)
        traj = analytic_trajectory(fb, phi, timestep=2e-3)
        if importlib.util.find_spec("pipeline.mjcf") is not None:
            import mujoco

            from ..mjcf import build_mjcf, compile_model

            xml = build_mjcf(fb, START_ANGLE, 1.0)
            model = compile_model(xml)
            data = mujoco.MjData(model)

            def steps_only() -> None:
                for _ in range(steps):
                    mujoco.mj_step(model, data)

            sim_us = best_time(steps_only, repeats) / steps * 1e6
            sim_name = "MuJoCo mj_step per step (pipeline.simulate not available)"
            note = "analytic motion logged; baseline is bare mj_step"
        else:
            note = "pipeline.simulate and pipeline.mjcf are not available: no simulation baseline"
    T = traj.steps

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        say(f"write {T} steps × {repeats}")

        def write() -> None:
            write_motion(path, traj, fourbar=fb, targets=targets, closest=targets, mjcf=xml)

        write_s = best_time(write, repeats)
        size = path.stat().st_size
        say("read back (salvage scan)")
        read_s = best_time(lambda: scan(path), repeats)

    write_us = write_s / T * 1e6
    return [
        BenchLine("mcap write per step", "µs/step", write_us, sim_us, sim_name,
                  note or f"{T} steps, 2 messages each (ratio < 1: logging costs more than simulating)"),
        BenchLine("mcap bytes per step", "B/step", size / T, note=f"zstd chunks, {size} bytes in all"),
        BenchLine("mcap read-back per step", "µs/step", read_s / T * 1e6,
                  note="fourbar inspect's salvage scan: every chunk decoded and CRC-checked"),
    ]
