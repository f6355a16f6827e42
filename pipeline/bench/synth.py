"""``fourbar bench synth``: the evolution on the Hsieh nine-pose task against scipy's
``differential_evolution`` on the same objective, and against the thesis' own linkage.

Lines:

* one start (a generated start, the task's penalty settings): wall time (median of repetitions) and
  iterations — the issue's bar is ≤ 50 ms;
* the multi-start (:data:`pipeline.synthesis.DEFAULT_STARTS` starts, serial);
* the race on the same objective ``Σ_j dist²(q_j, motion)`` (closest poses by
  :func:`pipeline.closest.closest_poses`, penalties off on both sides): the residual ``R`` of the
  multi-start is the mark; the flow's time is the time its starts, run one after another, need until
  one reaches ``R (1 + REACH_TOL)``; differential evolution (scipy defaults, ``polish=False`` so that
  no gradient method finishes its work, a seed, bounds from the task scale) runs until it reaches
  the same mark or its wall-time budget ends — then its time is a lower bound (noted, ratio ≥);
* the residual each reaches in the same wall time (the flow's time, and DE's whole budget);
* position RMS of the best result against the thesis' linkage measured the same way (closest
  poses, same metric) — the issue demands at most one third of it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..closest import closest_poses
from ..evolution import evolve
from ..fourbar import FourBar
from ..penalties import PenaltySettings
from ..starts import generated_start
from ..synthesis import DEFAULT_STARTS, pose_errors, synthesize
from ..task import Task, builtin_task_path, load_task
from . import BenchLine

TASK = "hsieh2017-9"
#: The flow "reaches" a residual when it is within this relative margin of it.
REACH_TOL = 1e-3
#: Differential evolution's wall-time budget (s), full and quick.
DE_BUDGET = 90.0
DE_BUDGET_QUICK = 8.0
#: Repetitions of the one-start timing, full and quick.
REPEATS = 10
REPEATS_QUICK = 3
#: Bounds of the differential-evolution search, in task scales: moving pivots within ``PIVOT_BOUND``
#: of the coupler origin, ground pivots within ``GROUND_BOUND`` of the targets' centre, lengths in
#: ``LENGTH_BOUNDS``.
PIVOT_BOUND = 1.0
GROUND_BOUND = 1.0
LENGTH_BOUNDS = (0.01, 1.5)
#: The bars of the issue.
ONE_START_BAR_MS = 50.0
SPEED_BAR = 100.0
THESIS_BAR = 3.0


def de_bounds(task: Task) -> list[tuple[float, float]]:
    """Bounds for ``s = (a1, b1, ξ1, η1, ρ1, a2, b2, ξ2, η2, ρ2)`` derived from the task scale."""
    L = task.scale
    c = task.poses[:, :2].mean(axis=0)
    dyad = [(-PIVOT_BOUND * L, PIVOT_BOUND * L)] * 2 + [
        (c[0] - GROUND_BOUND * L, c[0] + GROUND_BOUND * L),
        (c[1] - GROUND_BOUND * L, c[1] + GROUND_BOUND * L),
        (LENGTH_BOUNDS[0] * L, LENGTH_BOUNDS[1] * L),
    ]
    return dyad + dyad


class _Objective:
    """``Σ_j dist²`` with the project's closest poses; records (time, best so far) per evaluation."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self.t0 = time.perf_counter()
        self.best = np.inf
        self.trace: list[tuple[float, float]] = []
        n = len(task.poses)
        self.big = 1e6 * n * task.metric.mass * task.scale**2  # a four-bar that does not assemble

    def __call__(self, s: np.ndarray) -> float:
        fb = FourBar.from_params(s)
        f = self.big
        if fb.crank > 0 and fb.follower > 0 and fb.coupler_length > 0 and fb.ground_length > 0:
            d = closest_poses(fb, self.task.poses, self.task.metric).distance
            if np.all(np.isfinite(d)):
                f = float(np.sum(d**2))
        if f < self.best:
            self.best = f
            self.trace.append((time.perf_counter() - self.t0, f))
        return f

    def rms_at(self, t: float) -> float:
        """Best metric RMS found within the first ``t`` seconds (inf if none yet)."""
        vals = [f for (tt, f) in self.trace if tt <= t]
        return float(np.sqrt(min(vals) / len(self.task.poses))) if vals else float("inf")

    def time_to(self, rms: float) -> float | None:
        """When the best metric RMS first reached ``rms`` (None if never)."""
        target = rms**2 * len(self.task.poses)
        for tt, f in self.trace:
            if f <= target:
                return tt
        return None


def run_de(task: Task, target_rms: float, budget: float, seed: int = 0) -> tuple[_Objective, int, float]:
    """Differential evolution (restarted with a new seed whenever it converges) until ``target_rms``
    or ``budget`` seconds; returns the objective's record, the number of evaluations and the wall
    time."""
    from scipy.optimize import differential_evolution

    obj = _Objective(task)
    evals = [0]

    def f(s: np.ndarray) -> float:
        evals[0] += 1
        return obj(s)

    def stop(intermediate_result: object) -> None:
        if time.perf_counter() - obj.t0 > budget or obj.time_to(target_rms) is not None:
            raise StopIteration

    t0 = time.perf_counter()
    obj.t0 = t0
    # scipy's DE stops by its own convergence test long before the budget (it stalls far above the
    # flow's residual); restart it with the next seed so its whole budget is spent searching
    k = 0
    while time.perf_counter() - t0 <= budget and obj.time_to(target_rms) is None:
        differential_evolution(f, de_bounds(task), seed=seed + k, polish=False, callback=stop)
        k += 1
    return obj, evals[0], time.perf_counter() - t0


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    say = progress or (lambda s: None)
    task = load_task(builtin_task_path(TASK))
    n = len(task.poses)
    lines: list[BenchLine] = []

    # one start, the task's settings (the default use)
    settings = PenaltySettings.from_json(task.penalties)
    start = generated_start(task.poses, task.scale, np.random.default_rng(0))
    times, its = [], 0
    for _ in range(REPEATS_QUICK if quick else REPEATS):
        t = time.perf_counter()
        r = evolve(start, task.poses, task.metric, penalties=settings, scale=task.scale)
        times.append(time.perf_counter() - t)
        its = r.iterations
    t1 = float(np.median(times)) * 1e3
    say(f"one start: {t1:.1f} ms, {its} iterations, {r.status}")
    lines.append(BenchLine("one start (generated, task penalties): time", "ms", t1,
                           note=f"median of {len(times)}; {its} iterations, {r.status}; bar ≤ "
                           f"{ONE_START_BAR_MS:g} ms {'met' if t1 <= ONE_START_BAR_MS else 'NOT met'}"))
    lines.append(BenchLine("one start: iterations", "iterations", float(its)))

    # the multi-start, with the task's settings, and the mark of the race (penalties off)
    t = time.perf_counter()
    best = synthesize(task, starts=DEFAULT_STARTS, seed=0)
    t_multi = time.perf_counter() - t
    lines.append(BenchLine(f"multi-start ({DEFAULT_STARTS} starts, serial, task penalties)", "s", t_multi,
                           note=f"best metric RMS {best.errors.metric_rms:.5g}, {best.status}"))
    off = PenaltySettings.off()
    t = time.perf_counter()
    plain = synthesize(task, starts=DEFAULT_STARTS, seed=0, penalties=off)
    t_plain = time.perf_counter() - t
    mark = plain.errors.metric_rms * (1.0 + REACH_TOL)
    # the flow's time to the mark: its starts one after another until one gets there
    t = time.perf_counter()
    t_flow = None
    for ss in np.random.SeedSequence(0).spawn(DEFAULT_STARTS):  # the starts of make_starts, lazily
        fb = generated_start(task.poses, task.scale, np.random.default_rng(ss))
        r = evolve(fb, task.poses, task.metric, penalties=off, scale=task.scale)
        if r.residual <= mark:
            t_flow = time.perf_counter() - t
            break
    if t_flow is None:
        t_flow = t_plain
    say(f"flow reaches metric RMS {mark:.5g} in {t_flow:.3f} s; running differential evolution …")

    budget = DE_BUDGET_QUICK if quick else DE_BUDGET
    de, evals, t_de_total = run_de(task, mark, budget)
    t_de = de.time_to(mark)
    reached = t_de is not None
    t_de_report = t_de if t_de is not None else t_de_total
    say(f"differential evolution: {evals} evaluations in {t_de_total:.1f} s, best metric RMS "
        f"{de.rms_at(np.inf):.5g}" + ("" if reached else " (did not reach the mark)"))
    lines.append(BenchLine(
        f"time to metric RMS {mark:.5g} (penalties off)", "s", t_flow, t_de_report,
        "scipy differential_evolution",
        note=(f"DE reached it after {evals} evaluations" if reached else
              f"DE, restarted whenever it converged, did not reach it in its {budget:g} s budget "
              f"({evals} evaluations): its time is a lower bound and the ratio a lower bound (≥)")
        + f"; bar ≥ {SPEED_BAR:g}× {'met' if t_de_report / t_flow >= SPEED_BAR else 'NOT met'}"))
    lines.append(BenchLine(
        f"metric RMS within the flow's time ({t_flow:.3g} s)", "metric", plain.errors.metric_rms,
        de.rms_at(t_flow), "scipy differential_evolution",
        note="ratio = how many times larger DE's residual is (inf: no evaluation finished)"))
    lines.append(BenchLine(
        f"metric RMS within DE's wall time ({t_de_total:.3g} s)", "metric", plain.errors.metric_rms,
        de.rms_at(np.inf), "scipy differential_evolution",
        note=f"the flow's multi-start took {t_plain:.3g} s"))

    # against the thesis' linkage, measured the same way
    pub = task.published_solution
    if pub is not None:
        thesis = pose_errors(task.poses, closest_poses(pub, task.poses, task.metric))
        ratio = thesis.position_rms / plain.errors.position_rms
        verdict = "met" if ratio >= THESIS_BAR else "NOT met"
        lines.append(BenchLine(
            "position RMS of the best unpenalized result", "length", plain.errors.position_rms,
            thesis.position_rms, "Hsieh (2017) thesis linkage",
            note=f"closest poses, same metric; max {plain.errors.position_max:.3g} vs "
            f"{thesis.position_max:.3g}, angle max {plain.errors.angle_max_deg:.3g}° vs "
            f"{thesis.angle_max_deg:.3g}°; bar: at most a third ({verdict})"))
    say(f"{n} poses, scale {task.scale:.3g}")
    return lines
