"""Benchmark: build, compile and sweep one four-bar in MuJoCo (target ≤ 50 ms for 2000 steps).

Lines (times are the minimum over repetitions; the machine has 2 cores shared with other work):

* **build + compile + sweep**: :func:`pipeline.mjcf.build_mjcf` + :func:`pipeline.simulate.simulate`
  (RK4, per-step drive update, ``mj_kinematics`` and recording), against the bare MuJoCo loop on the
  same compiled model with the same drive (``eq_data`` update + ``mj_step`` only, no readout or
  recording): ratio = bare / project, the share of the time MuJoCo itself takes.
* **per step**: the same two, in µs per step, so the MCAP benchmark's write cost per step can be put
  next to it.
* **build + compile**: the MJCF text and ``MjModel.from_xml_string``.
* **implicitfast sweep**: the same sweep with the cheaper integrator the notes measured, and the loop
  gap of each (the reason RK4 is the default).
* **verify**: :func:`pipeline.verify.verify` end to end for five targets on one circuit (closest
  poses, model, sweep, distances, health), next to the sweep alone.
* **analytic sweep**: :func:`pipeline.fourbar.configuration` at the same 2001 crank angles, the
  kinematic ground truth the simulation is checked against.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from . import BenchLine, best_time

#: The crank-rocker of the notes (a=.1, b=.35, c=.3, d=.3) with an offset coupler frame.
FOURBAR_JSON = {"ground": [[0.0, 0.0], [0.3, 0.0]], "coupler": [[0.02, -0.01], [0.36, 0.05]],
                "crank": 0.1, "follower": 0.3}
START_ANGLE = 0.7
STEPS = 2000


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    from ..fourbar import FourBar, configuration
    from ..mjcf import build_mjcf, compile_model
    from ..simulate import simulate

    say = progress or (lambda _s: None)
    repeats = 2 if quick else 7
    fb = FourBar.from_json(FOURBAR_JSON)
    size = fb.size

    say(f"build + compile + sweep {STEPS} steps × {repeats}")
    gaps: dict[str, float] = {}

    def project() -> None:
        tr = simulate(fb, START_ANGLE, 1.0, steps=STEPS, xml=build_mjcf(fb, START_ANGLE, 1.0))
        gaps["RK4"] = tr.max_gap

    t_project = best_time(project, repeats)
    t_build = best_time(lambda: compile_model(build_mjcf(fb, START_ANGLE, 1.0)), repeats)

    xml = build_mjcf(fb, START_ANGLE, 1.0)
    model = compile_model(xml)
    data = mujoco.MjData(model)

    from ..simulate import command, sweep_waypoints

    _, theta = command(sweep_waypoints(fb, START_ANGLE), STEPS, float(model.opt.timestep))
    q0 = float(model.qpos0[model.joint("crank").qposadr[0]])
    reference = (theta - q0).tolist()
    drive = model.equality("drive").data

    def bare() -> None:  # the same drive, no mj_kinematics, no recording
        mujoco.mj_resetDataKeyframe(model, data, model.key("start").id)
        drive[0] = 0.0
        for k in range(1, STEPS + 1):
            drive[0] = reference[k]
            mujoco.mj_step(model, data)

    say("bare mj_step loop")
    t_bare = best_time(bare, repeats)

    say("implicitfast sweep")
    def implicit() -> None:
        tr = simulate(fb, START_ANGLE, 1.0, steps=STEPS, xml=xml, integrator="implicitfast")
        gaps["implicitfast"] = tr.max_gap

    t_implicit = best_time(implicit, repeats)

    say("verify")
    from types import SimpleNamespace

    from ..metric import Metric
    from ..verify import verify

    poses = configuration(fb, np.array([0.3, 1.4, 2.9, 4.4, 5.6]), 1.0).pose
    task = SimpleNamespace(poses=poses, metric=Metric.default_for(poses), ordered=False)
    verdicts: list[str] = []
    t_verify = best_time(lambda: verdicts.append(verify(fb, task, steps=STEPS).verdict), repeats)

    phi = START_ANGLE + np.linspace(0.0, 2.0 * np.pi, STEPS + 1)
    t_analytic = best_time(lambda: configuration(fb, phi, 1.0), repeats)

    n = STEPS + 1
    return [
        BenchLine("sim build+compile+sweep", "ms", t_project * 1e3, t_bare * 1e3,
                  "bare driven mj_step loop (no readout)",
                  f"{STEPS} steps, RK4, dt 2 ms; target ≤ 50 ms; loop gap {gaps['RK4'] / size:.1e} of size"),
        BenchLine("sim per step", "µs/step", t_project / n * 1e6, t_bare / STEPS * 1e6,
                  "bare driven mj_step", "drive update + mj_step + mj_kinematics + recording"),
        BenchLine("sim build+compile", "ms", t_build * 1e3, note="MJCF text (ElementTree) + from_xml_string"),
        BenchLine("sim sweep, implicitfast", "ms", t_implicit * 1e3, t_project * 1e3, "RK4 sweep (default)",
                  f"loop gap {gaps['implicitfast'] / size:.1e} of size vs RK4 {gaps['RK4'] / size:.1e}"),
        BenchLine("sim verify (5 targets)", "ms", t_verify * 1e3, t_project * 1e3, "the sweep alone",
                  f"closest poses + model + sweep + distances + health; verdict {verdicts[-1]}"),
        BenchLine("sim analytic sweep", "ms", t_analytic * 1e3, t_project * 1e3, "MuJoCo sweep",
                  f"pipeline.fourbar.configuration at the same {n} crank angles"),
    ]
