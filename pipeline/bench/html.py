"""Benchmark: writing ``report.html`` (issue budget: ≤ 0.5 s per run, ≤ 2 MB), next to the figures.

One real run of the built-in ``hsieh2017-9`` task (few starts: the synthesis is not what is measured)
gives a report, its four-bar and, re-verified in MuJoCo, the simulated trajectory. Lines (times are the
minimum over repetitions):

* **write report.html**: :func:`pipeline.html.write_page` for that run, against the figures stage of
  the same run (``poses.png``, ``coupler_curve.png``, ``residual.png`` and ``motion.gif``, the
  matplotlib drawings the page stands beside): ratio = figures / page;
* **report.html size**: the page's bytes, against the 2 MB bound.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable

from . import BenchLine, best_time

#: The task of the benchmark and its number of starts.
TASK = "hsieh2017-9"
STARTS = 8


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    from ..animation import write_gif
    from ..closest import closest_poses
    from ..executors import SerialExecutor
    from ..fourbar import FourBar
    from ..html import MAX_PAGE_BYTES, write_page
    from ..plots import plot_coupler_curve, plot_poses, plot_residual
    from ..runner import execute
    from ..task import builtin_task_path, load_task
    from ..verify import verify

    say = progress or (lambda _s: None)
    repeats = 2 if quick else 5
    with tempfile.TemporaryDirectory() as d:
        say(f"one run of {TASK} ({STARTS} starts)")
        outcome = execute(builtin_task_path(TASK), out=d, starts=STARTS, executor=SerialExecutor())
        report = outcome.report
        task = load_task(os.path.join(outcome.run_dir, "task.json"))
        fb = FourBar.from_json(report["fourbar"])
        closest = closest_poses(fb, task.poses, task.metric)
        traj = verify(fb, task, closest=closest, mjcf_path=os.path.join(d, "model.xml")).trajectory
        assert traj is not None
        residuals = [r["residual"] for r in report["synthesis"]["history"]]
        page = os.path.join(d, "report.html")

        say(f"write report.html × {repeats}")
        t_page = best_time(lambda: write_page(page, report, task, fb, traj), repeats)
        size = os.path.getsize(page)

        def figures() -> None:
            plot_residual(os.path.join(d, "residual.png"), residuals)
            plot_poses(os.path.join(d, "poses.png"), fb, task, closest)
            plot_coupler_curve(os.path.join(d, "coupler_curve.png"), fb, task, closest)
            write_gif(os.path.join(d, "motion.gif"), fb, traj.coupler_pose, task.poses)

        say(f"figures and GIF × {repeats}")
        t_figures = best_time(figures, repeats)
    return [
        BenchLine("write report.html", "s", t_page, t_figures, "the run's PNG figures and GIF (matplotlib)",
                  f"{TASK}, {traj.steps} simulated steps; budget 0.5 s"),
        BenchLine("report.html size", "kB", size / 1e3, MAX_PAGE_BYTES / 1e3, "the 2 MB bound",
                  "ratio: how many times the page fits in the bound"),
    ]
