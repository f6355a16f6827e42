"""``fourbar bench run``: the whole default ``fourbar run`` (the Hsieh task, 32 starts, penalties on,
local processes), warm and cold, against the bare evolution as the baseline.

Every run is a whole process (``python -m pipeline run --quiet`` in a fresh output folder), timed
from outside, so imports, the kernels' loading, the worker pool and every stage count. Lines:

* ``run warm``: the median wall time of ``repeats`` runs after one run that fills numba's cache,
  against the bare evolution: the same 32 starts with no penalties, serial, in this process (the
  issue: a whole run at most 1.6 times its synthesis);
* ``run after build``: the first run of a copy of the package whose kernels were compiled as the
  build backend compiles them at install (:func:`pipeline.build_backend.compile_kernels`, its time in
  the note), against the warm run (the issue: the first run after an install at most twice a warm
  one);
* ``run cold``: one run with numba's JIT (``FOURBAR_KERNELS=jit``: as if the extension module of
  :mod:`pipeline.kernels` were missing or stale) and a fresh numba cache folder (``NUMBA_CACHE_DIR``):
  a run that compiles (another numba than the build's, a kernel's source changed), against the warm
  run;
* ``stage …``: the split of the last warm run by stage (its report.json timings), each against the
  run's total: the stages of the main process one after the other (``figures wait``: what it waited
  for the figures after its own stages), so that they add up to about the total;
* ``figures drawn``: the seconds spent drawing the figures and the GIF, in a process of their own beside
  the simulation and the recording, against what the run waited for them (the note: how much of the
  drawing the overlap hid);
* ``outside the run``: the process's wall time less the report's total (the interpreter, the imports
  before the run starts, the worker pool's shutdown, the exit), against the wall time;
* ``run CPU``: the median CPU time of the warm runs (user and system seconds of the run's process and
  of every process it waited for: the workers, the figures' process and its lanes) against their
  median wall time: how many cores the run keeps busy, and the CPU time over the cores, below which
  no run of the same work can go;
* ``run / synthesis``: the last warm run's total against its synthesis stage (and against the
  synthesis with the ``compile`` stage before it: the kernels loaded and the workers forked);
* ``iteration penalized``: the time of one evolution iteration with the default run's penalties
  (drivable mode: the closest poses on one drivable arc) against one without (serial, in this process,
  warm; the issue: at most 1.3 times).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

from ..evolution import evolve
from ..penalties import PenaltySettings
from ..runner import DEFAULT_STARTS, penalty_settings
from ..synthesis import make_starts, synthesize
from ..task import builtin_task_path, load_task
from . import BenchLine

TASK = "hsieh2017-9"
#: Warm runs timed, full and quick.
REPEATS = 5
REPEATS_QUICK = 1
#: Repetitions of the iteration timing (all starts evolved each time; the fastest counts).
ITERATION_REPEATS = 5
#: The report's stages of the main process, in the order of a run (one after the other: they add up to
#: about the total).
STAGES = ("load", "compile", "synthesis", "analysis", "simulation", "recording", "figures_wait", "html")


def _built_copy(tree: str) -> tuple[str, float, bool]:
    """A copy of the package (``pipeline/`` and ``mjcf_templates/``, without compiled caches) under
    ``tree``, its kernels compiled as the build backend does: ``(root, seconds, compiled)``."""
    from ..build_backend import compile_kernels

    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for name in ("pipeline", "mjcf_templates"):
        shutil.copytree(os.path.join(here, name), os.path.join(tree, name),
                        ignore=shutil.ignore_patterns("__pycache__", "_kernels_aot*", "fourbar-aot-*"))
    t0 = time.perf_counter()
    ok = compile_kernels(tree)
    return tree, time.perf_counter() - t0, ok


def _children_cpu() -> float:
    """User and system seconds of this process's waited-for children (and theirs) so far."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _run_once(env: dict[str, str]) -> tuple[float, dict[str, Any]]:
    """One whole ``fourbar run`` process: its wall time (s) and its report's timings, with ``"cpu"``
    added: the user and system seconds of the process and every process it waited for (the workers,
    the figures' process and its lanes)."""
    with tempfile.TemporaryDirectory(prefix="fourbar-bench-run-") as out:
        cpu0, t0 = _children_cpu(), time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipeline", "run", "--out", out, "--quiet"], env=env,
                       check=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
        (run_dir,) = (d for d in os.listdir(out) if not d.startswith("."))
        with open(os.path.join(out, run_dir, "report.json"), encoding="utf-8") as fh:
            return wall, {**json.load(fh)["timings"], "cpu": cpu}


def iteration_times(repeats: int = ITERATION_REPEATS) -> tuple[float, float]:
    """Seconds per evolution iteration on the Hsieh task's default starts, with the default run's
    penalties and without (serial, warm: each setting is evolved once before it is timed; the two
    alternate, and the fastest of ``repeats`` passes of each counts, so that a busy machine slows
    both alike)."""
    task = load_task(builtin_task_path(TASK))
    starts = [fb for fb, _ in make_starts(task, DEFAULT_STARTS, 0)]
    settings = (penalty_settings(task), PenaltySettings.off())
    best = [float("inf"), float("inf")]
    for st in settings:
        evolve(starts[0], task.poses, task.metric, penalties=st, scale=task.scale)
    for _ in range(repeats):
        for k, st in enumerate(settings):
            t0 = time.perf_counter()
            its = sum(evolve(fb, task.poses, task.metric, penalties=st, scale=task.scale).iterations
                      for fb in starts)
            best[k] = min(best[k], (time.perf_counter() - t0) / its)
    return best[0], best[1]


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    say = progress or (lambda _: None)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
         *([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])])}
    task = load_task(builtin_task_path(TASK))
    say("bare evolution: 32 starts, no penalties, serial …")
    synthesize(task, starts=2, penalties=PenaltySettings.off())  # warm (kernels, caches)
    t0 = time.perf_counter()
    synthesize(task, starts=DEFAULT_STARTS, penalties=PenaltySettings.off())
    bare = time.perf_counter() - t0
    say("warm runs (whole processes) …")
    _run_once(env)  # fills the cache
    warm = [_run_once(env) for _ in range(REPEATS_QUICK if quick else REPEATS)]
    walls = [w for w, _ in warm]
    timings = warm[-1][1]
    say("the kernels compiled as at install, then the first run …")
    with tempfile.TemporaryDirectory(prefix="fourbar-bench-build-") as tree:
        root, build_s, built = _built_copy(tree)
        clean = {k: v for k, v in env.items() if k != "NUMBA_CACHE_DIR"}
        after_build, _ = _run_once({**clean, "PYTHONPATH": root})
    say("cold run (numba's JIT, a fresh numba cache folder) …")
    with tempfile.TemporaryDirectory(prefix="fourbar-bench-numba-") as cache:
        cold, cold_timings = _run_once({**env, "NUMBA_CACHE_DIR": cache, "FOURBAR_KERNELS": "jit"})
    say("iterations …")
    pen, off = iteration_times(2 if quick else ITERATION_REPEATS)
    warm_s = statistics.median(walls)
    lines = [
        BenchLine("run warm", "s", warm_s, bare, "bare evolution (32 starts, no penalties, serial)",
                  note=f"median of {len(walls)}; min {min(walls):.2f}, max {max(walls):.2f}; "
                  f"run / bare = {warm_s / bare:.2f}"),
        BenchLine("run after build", "s", after_build, warm_s, "run warm",
                  note=f"kernels compiled by the build step in {build_s:.1f} s"
                  f"{'' if built else ' (FAILED: the run compiled them)'}; "
                  f"first run / warm = {after_build / warm_s:.2f}"),
        BenchLine("run cold", "s", cold, warm_s, "run warm",
                  note=f"JIT, fresh NUMBA_CACHE_DIR; compile {cold_timings.get('compile', 0.0):.2f} s; "
                  f"cold / warm = {cold / warm_s:.2f}"),
    ]
    total = float(timings["total"])
    for st in STAGES:
        if st in timings:
            lines.append(BenchLine(f"stage {st.replace('_', ' ')}", "s", float(timings[st]), total,
                                   "the run's total"))
    drawn, waited = float(timings.get("figures", 0.0)), float(timings.get("figures_wait", 0.0))
    lines.append(BenchLine("figures drawn", "s", drawn, waited, "what the run waited for them",
                           note=f"beside the simulation and the recording; {max(drawn - waited, 0.0):.2f} s "
                           "of the drawing hidden by the overlap"))
    wall = walls[-1]
    lines.append(BenchLine("outside the run", "s", wall - total, wall, "the process's wall time",
                           note="interpreter, imports before the run, pool shutdown, exit"))
    cpus = [float(t["cpu"]) for _, t in warm]
    cpu, cores = statistics.median(cpus), os.cpu_count() or 1
    lines.append(BenchLine("run CPU", "s", cpu, warm_s, "run warm (wall)",
                           note=f"user + system of every process, median of {len(cpus)}; "
                           f"{cpu / warm_s:.2f} of the {cores} cores busy on average; on {cores} cores "
                           f"no run of this much work takes less than {cpu / cores:.2f} s"))
    prepared = float(timings["synthesis"]) + float(timings.get("compile", 0.0))
    lines.append(BenchLine("run / synthesis", "s", total, float(timings["synthesis"]), "its synthesis",
                           note=f"total / synthesis = {total / float(timings['synthesis']):.2f}; "
                           f"wall / synthesis = {wall / float(timings['synthesis']):.2f}; total / (kernels "
                           f"loaded and workers started + synthesis) = "
                           f"{total / prepared:.2f}"))
    lines.append(BenchLine("iteration penalized", "ms", 1e3 * pen, 1e3 * off, "unpenalized iteration",
                           note=f"penalized / unpenalized = {pen / off:.2f}"))
    return lines
