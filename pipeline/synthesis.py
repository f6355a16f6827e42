"""Multi-start synthesis of a four-bar for a task (SPEC §4; seed paper §3–5).

:func:`synthesize` draws the starts (generated ones, :func:`pipeline.starts.generated_start`, or a
user-given four-bar and perturbations of it), runs one evolution per start
(:func:`pipeline.evolution.evolve`) through ``executor.map`` and ranks the results: those that
:func:`pipeline.penalties.feasible` accepts first, then by metric RMS. Every start carries its own
seed (a child of ``numpy.random.SeedSequence(seed)``), so the results do not depend on the executor.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .closest import ClosestPoses, closest_poses
from .compiled import prepare_workers, warm_up
from .drivable import PIVOTS, arc_closest, arcs, best_pivot, drivability_by_pivot, driven, swapped
from .errors import InputError
from .evolution import MAX_ITERATIONS, RESIDUAL_TOL, EvolutionResult, IterationRecord, Status, evolve, polish
from .executors import Executor, Outcome, SerialExecutor, WorkerLost
from .fourbar import FourBar
from .metric import Metric
from .penalties import PenaltySettings, default_settings, feasible
from .se2 import Array, angle_difference
from .starts import exact_starts, generated_start, perturbed_start
from .task import Task

#: Default number of starts and of distinct results kept.
DEFAULT_STARTS = 8
DEFAULT_KEEP = 3
#: Two results are the same four-bar when their parameters (either dyad order) differ by less than
#: this fraction of the task scale. Not tighter: runs that stop balanced against penalty rows end
#: up to a few thousandths of the scale apart at the same local optimum (Hsieh task, default
#: penalties), and the multi-start returns distinct optima, not copies of one.
DISTINCT_TOL = 1e-2
#: In drivable mode every ``ROWS_FIRST_EVERY``-th start first evolves under the penalty rows of SPEC §5
#: (folding, branch and transmission rows at the global closest poses, :meth:`PenaltySettings.rows_mode`)
#: and then on the drivable arc; the others evolve on the arc from the start. The two kinds find
#: different optima: on the Hsieh task the rows-first starts reach position RMS 0.19–0.20 (the arc
#: from a generated start mostly 0.5–1.3), on generated exact drivable tasks the arc-first ones are as
#: good and four times cheaper. A multi-start takes the best of both.
ROWS_FIRST_EVERY = 2
#: Start indices (mod 4) drawn as exploring starts in drivable mode (module doc of
#: :mod:`pipeline.starts`): with ROWS_FIRST_EVERY = 2, one of each kind every four starts.
EXPLORING = (1, 2)
#: With at most this many targets every start explores: through five or six poses nearly every
#: candidate dyad fits well, so the sharp draw keeps drawing the same (often defective) exact dyads
#: (figure3-5: metric RMS 0.30–0.35 with half the starts sharp, 0.280–0.284 with none, seeds 0–2).
EXPLORE_ALL_POSES = 6
#: Redraws of a generated start without a drivable arc (drivable mode) before it is used anyway.
MAX_REDRAWS = 50
#: Upper bound on the number of starts accepted (by the library and by ``fourbar run`` alike).
MAX_STARTS = 10_000
#: The random stream of the exact starts' subsets: ``default_rng([seed, EXACT_STREAM])``.
EXACT_STREAM = 12


@dataclass(frozen=True)
class Errors:
    """Errors of closest poses against the targets: ``metric_rms = √mean dist²`` (the evolution's
    objective), the RMS and max distance between the coupler origins (length units) and the max
    wrapped angle difference in degrees. Also readable as ``errors["metric_rms"]``."""

    metric_rms: float
    position_rms: float
    position_max: float
    angle_rms_deg: float
    angle_max_deg: float

    def __getitem__(self, key: str) -> float:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return float(getattr(self, key))

    def to_json(self) -> dict[str, float]:
        return asdict(self)


def pose_errors(targets: ArrayLike, closest: ClosestPoses) -> Errors:
    """:class:`Errors` of ``closest`` against ``targets (n, 3)`` (``inf``/NaN if not assembled)."""
    q = np.asarray(targets, dtype=float).reshape(-1, 3)
    p = np.asarray(closest.pose, dtype=float).reshape(-1, 3)
    d = np.asarray(closest.distance, dtype=float)
    pos = np.hypot(*(p[:, :2] - q[:, :2]).T)
    ang = np.degrees(np.abs(angle_difference(p[:, 2], q[:, 2])))
    return Errors(metric_rms=float(np.sqrt(np.mean(d**2))), position_rms=float(np.sqrt(np.mean(pos**2))),
                  position_max=float(np.max(pos)), angle_rms_deg=float(np.sqrt(np.mean(ang**2))),
                  angle_max_deg=float(np.max(ang)))


@dataclass(frozen=True, eq=False)
class Candidate:
    """One evolved start: its result, errors, feasibility, and where it came from (``index`` of the
    start, ``generated`` or not, the start four-bar) and how long it took (seconds)."""

    index: int
    start: FourBar
    generated: bool
    result: EvolutionResult
    errors: Errors
    feasible: bool
    seconds: float
    #: When it ended (``time.time()`` in the process that ran it; for progress displays).
    finished: float = 0.0
    #: Four-bars without a drivable arc turned away before this start was drawn (:func:`draw_start`).
    rejected: int = 0

    @property
    def fourbar(self) -> FourBar:
        return self.result.fourbar

    @property
    def closest(self) -> ClosestPoses:
        return self.result.closest

    @property
    def status(self) -> Status:
        return self.result.status

    @property
    def history(self) -> tuple[IterationRecord, ...]:
        return self.result.history

    def to_json(self) -> dict[str, Any]:
        return {"start_index": self.index, "generated": self.generated, "start": self.start.to_json(),
                "fourbar": self.fourbar.to_json(), "status": str(self.status),
                "message": self.result.message, "iterations": self.result.iterations,
                "errors": self.errors.to_json(), "feasible": self.feasible, "seconds": self.seconds,
                "derivative_error": self.result.derivative_error}


@dataclass(frozen=True, eq=False)
class SynthesisResult:
    """The best result (``fourbar``, ``closest``, ``errors``, ``status``, ``history`` are the best
    candidate's), the best ``keep`` distinct ``candidates`` (best first), ``all`` the candidates of
    every start in start order, and ``timings`` in seconds."""

    fourbar: FourBar
    closest: ClosestPoses
    errors: Errors
    status: Status
    history: tuple[IterationRecord, ...]
    feasible: bool
    candidates: tuple[Candidate, ...]
    all: tuple[Candidate, ...]
    timings: dict[str, Any] = field(default_factory=dict)

    @property
    def best(self) -> Candidate:
        return self.candidates[0]

    @property
    def residuals(self) -> Array:
        """The metric RMS of the best candidate at every iterate."""
        return self.best.result.residuals

    def to_json(self) -> dict[str, Any]:
        return {"fourbar": self.fourbar.to_json(), "errors": self.errors.to_json(),
                "status": str(self.status), "feasible": self.feasible,
                "history": [asdict(r) for r in self.history],
                "candidates": [c.to_json() for c in self.candidates], "starts": len(self.all),
                "timings": self.timings}


@dataclass(frozen=True, eq=False)
class _Job:
    """One start's work: everything it needs, picklable."""

    plan: StartPlan
    targets: Array
    metric: Metric
    settings: PenaltySettings
    scale: float
    ordered: bool
    max_iterations: int
    tolerance: float
    check_derivatives: bool
    driver: str = "either"


def _run_start(job: _Job) -> Candidate:
    """Evolve one start (module level, so process and Dask executors can pickle it)."""
    t = time.perf_counter()
    start, generated, rejected = draw_start(job.plan, job.targets, job.scale)
    kw: dict[str, Any] = {"scale": job.scale, "max_iterations": job.max_iterations,
                          "tolerance": job.tolerance, "check_derivatives": job.check_derivatives,
                          "ordered": job.ordered, "driver": job.driver}
    first: EvolutionResult | None = None
    if job.settings.drivable and job.plan.index % ROWS_FIRST_EVERY == ROWS_FIRST_EVERY - 1:
        first = evolve(start, job.targets, job.metric, penalties=job.settings.rows_mode(), **kw)
        if first.status != Status.DIVERGED and first.fourbar.is_finite():
            start = first.fourbar
    res = evolve(start, job.targets, job.metric, penalties=job.settings, **kw)
    res = polish(res, job.targets, job.metric, job.settings, ordered=job.ordered, scale=job.scale)
    if first is not None:  # one history: the rows phase, then the arc phase
        n = len(first.history)
        res = replace(res, history=first.history + tuple(replace(r, iteration=r.iteration + n)
                                                         for r in res.history))
    res = _drive_better_pivot(res, job)
    errs = pose_errors(job.targets, res.closest)
    ok = bool(res.closest.assembled and res.status != Status.DIVERGED
              and feasible(res.fourbar, res.closest, job.settings, job.ordered))
    return Candidate(index=job.plan.index, start=start, generated=generated, result=res, errors=errs,
                     feasible=ok, seconds=time.perf_counter() - t, finished=time.time(), rejected=rejected)


def _drive_better_pivot(res: EvolutionResult, job: _Job) -> EvolutionResult:
    """The result with its crank at the better ground pivot (:func:`pipeline.drivable.best_pivot`
    judged at its closest poses): the dyads are swapped when B0 wins, and the closest poses relabelled
    (in arc mode, assigned again on the swapped four-bar's arcs)."""
    fb, cl = res.fourbar, res.closest
    if not (cl.assembled and fb.is_finite()):
        return res
    mu_min = job.settings.transmission_bound
    pick = best_pivot(drivability_by_pivot(fb, cl.pose, mu_min, job.ordered),
                      job.driver if job.driver == "either" else "A0")
    if pick == "A0":
        return res
    other = swapped(fb)
    if job.settings.drivable:
        ac = arc_closest(other, job.targets, job.metric, mu_min, job.ordered, driver="A0")
        if ac is None or ac.cost > float(np.sum(cl.distance**2)) * (1.0 + 1e-9) + _rounding_cost(job):
            return res  # the swap would cost accuracy: keep the evolution's own choice
        new_cl = ac.closest
    else:
        new_cl = closest_poses(other, job.targets, job.metric)
    return replace(res, fourbar=other, closest=new_cl, residual=float(np.sqrt(np.mean(new_cl.distance**2))))


def _rounding_cost(job: _Job) -> float:
    """The cost ``Σ dist²`` that rounding alone gives an exact fit of ``job``'s targets: RMS distance
    :data:`~pipeline.evolution.RESIDUAL_TOL` (the evolution's exact fit) times ``√M`` times the size of
    the coordinates, the task's scale plus its distance from the origin (a task far from it rounds its
    poses there). Below it two fits are equally exact, and the better pivot decides between them:
    without it the pivot of an exact answer depended on which orientation rounded lower, and a task
    moved or turned could come back with the other pivot driven."""
    q = np.asarray(job.targets, dtype=float).reshape(-1, 3)
    size = job.scale + (float(np.max(np.abs(q[:, :2]))) if len(q) else 0.0)
    return len(q) * (RESIDUAL_TOL * float(np.sqrt(job.metric.mass)) * size) ** 2


def _same(a: FourBar, b: FourBar, tol: float) -> bool:
    pa, pb = a.params, b.params
    swapped = np.concatenate([pb[5:], pb[:5]])
    return bool(np.max(np.abs(pa - pb)) < tol or np.max(np.abs(pa - swapped)) < tol)


def _exact_count(task: Task, starts: int) -> int:
    """How many starts come from exact five-pose dyads: half (at least one); a quarter with at most
    :data:`EXPLORE_ALL_POSES` targets, where exploring starts find the drivable optima that exact
    dyads, exact but often defective, miss (figure3-5)."""
    return max(1, starts // (4 if len(task.poses) <= EXPLORE_ALL_POSES else 2))


@dataclass(frozen=True, eq=False)
class StartPlan:
    """How one start of a multi-start is drawn (:func:`draw_start`), picklable, so that a worker
    process draws its own start: ``exact`` the shape parameters ``(10,)`` of an exact five-pose
    four-bar to use if it has a drivable arc, ``initial`` those of the user's four-bar (``index`` 0:
    itself, later: a perturbation of it), otherwise a generated start (``explore``: an exploring one)
    from the generator of ``seed``; ``mu_min`` (radians) in drivable mode, ``pivots`` that may drive."""

    index: int
    seed: np.random.SeedSequence
    exact: Array | None = None
    initial: Array | None = None
    explore: bool = False
    mu_min: float | None = None
    pivots: tuple[str, ...] = PIVOTS


def plan_starts(task: Task, starts: int, seed: int, initial: FourBar | None = None,
                mu_min: float | None = None) -> list[StartPlan]:
    """The plans of :func:`make_starts` (its doc), one seed each; only the exact dyads are computed
    here (they are drawn jointly, from ``seed``)."""
    seeds = np.random.SeedSequence(seed).spawn(starts)
    pivots = PIVOTS if task.driver == "either" else (task.driver,)
    exact = [] if initial is not None else exact_starts(  # ≥ 5 poses: from exact five-pose dyads
        task.poses, task.metric, task.scale, np.random.default_rng([seed, EXACT_STREAM]),
        _exact_count(task, starts))
    plans = []
    for k, ss in enumerate(seeds):
        explore = mu_min is not None and (k % 4 in EXPLORING or len(task.poses) <= EXPLORE_ALL_POSES)
        plans.append(StartPlan(index=k, seed=ss, exact=exact[k].params if k < len(exact) else None,
                               initial=initial.params if initial is not None else None, explore=explore,
                               mu_min=mu_min, pivots=pivots))
    return plans


def draw_start(plan: StartPlan, poses: ArrayLike, scale: float) -> tuple[FourBar, bool, int]:
    """The start of ``plan`` for targets ``poses (n, 3)`` of length scale ``scale``: ``(four-bar,
    generated, rejected)``, ``rejected`` counting the four-bars turned away for want of a drivable
    arc (:func:`make_starts`)."""
    rng = np.random.default_rng(plan.seed)
    if plan.initial is not None:
        init = FourBar.from_params(plan.initial)
        return (init, False, 0) if plan.index == 0 else (perturbed_start(init, rng), False, 0)

    def has_arc(fb: FourBar) -> bool:
        return plan.mu_min is None or any(arcs(driven(fb, p), plan.mu_min) for p in plan.pivots)

    if plan.exact is not None:
        fb = FourBar.from_params(plan.exact)
        if has_arc(fb):
            return fb, True, 0
    rejected = int(plan.exact is not None)
    fb = generated_start(poses, scale, rng, plan.explore)
    for _ in range(MAX_REDRAWS if plan.mu_min is not None else 0):
        if has_arc(fb):
            break
        rejected += 1
        fb = generated_start(poses, scale, rng, plan.explore)
    return fb, True, rejected


def make_starts(task: Task, starts: int, seed: int, initial: FourBar | None = None,
                mu_min: float | None = None, rejected: list[int] | None = None) -> list[tuple[FourBar, bool]]:
    """The starts of a multi-start: ``(four-bar, generated)`` pairs, one seed each.

    Without ``initial``, ``starts`` generated four-bars, the first up to half of them (at least one)
    from exact dyads through five-pose subsets for a task of five poses or more
    (:func:`pipeline.starts.exact_starts`, drawn from ``seed``); with it, ``initial`` itself and
    ``starts − 1`` perturbations of it (:func:`pipeline.starts.perturbed_start`). With ``mu_min``
    (radians; drivable mode) the generated starts of index ``k`` with ``k % 4`` in :data:`EXPLORING`
    are exploring ones (:func:`pipeline.starts.generated_start` with ``explore``), so that with
    :data:`ROWS_FIRST_EVERY` the four kinds (sharp or exploring, arc or rows first) take turns; a
    start counts only if it has a drivable arc (:func:`pipeline.drivable.arcs`, at the task's
    driver): an exact start without one gives way to a generated start, a generated one is redrawn
    from the same seed's generator, up to ``MAX_REDRAWS`` times; ``rejected`` (a list) receives the
    count of starts turned away. :func:`synthesize` draws the same starts, each in the process that
    evolves it (:func:`plan_starts`, :func:`draw_start`).
    """
    drawn = [draw_start(p, task.poses, task.scale) for p in plan_starts(task, starts, seed, initial, mu_min)]
    if rejected is not None:
        rejected.append(sum(r for _, _, r in drawn))
    return [(fb, gen) for fb, gen, _ in drawn]


def synthesize(
    task: Task,
    *,
    starts: int = DEFAULT_STARTS,
    seed: int = 0,
    initial: FourBar | None = None,
    penalties: PenaltySettings | None = None,
    executor: Executor | None = None,
    max_iterations: int = MAX_ITERATIONS,
    tolerance: float = RESIDUAL_TOL,
    keep: int = DEFAULT_KEEP,
    progress: Callable[[str], None] | None = None,
    check_derivatives: bool = False,
) -> SynthesisResult:
    """Synthesize a four-bar for ``task`` by multi-start evolution (module doc).

    ``starts`` evolutions (seeded by ``seed``) from generated four-bars, or from ``initial`` and its
    perturbations; ``penalties`` default to :func:`pipeline.penalties.default_settings` of the task's
    ``penalties`` (drivable mode, transmission within [30°, 150°]; :meth:`PenaltySettings.off` for none);
    ``executor`` (default serial) runs the starts; ``max_iterations`` and ``tolerance`` go to
    :func:`pipeline.evolution.evolve`; ``keep`` distinct results are returned as ``candidates``;
    ``progress(line)`` gets one line per stage. Bad options raise :class:`InputError`.
    """
    if not isinstance(task, Task):
        raise InputError("task", f"must be a Task (see pipeline.load_task), not {type(task).__name__}")
    check_callers(penalties=penalties, executor=executor, progress=progress)
    _check_int(starts, "starts", 1, MAX_STARTS)
    _check_int(seed, "seed", 0, None)
    _check_int(max_iterations, "max_iterations", 1, None)
    _check_int(keep, "keep", 1, None)
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not tolerance >= 0:
        raise InputError("tolerance", "must be a number ≥ 0")
    if initial is not None and not isinstance(initial, FourBar):
        raise InputError("initial", "must be a FourBar (see pipeline.load_fourbar)")
    settings = penalties if penalties is not None else default_settings(task.penalties)
    executor = executor if executor is not None else SerialExecutor()
    # the kernels: compiled (or loaded) here before any worker process starts, so that they are
    # compiled once and the workers fork with them loaded (:func:`pipeline.compiled.prepare_workers`)
    t_compile = warm_up(progress)
    prepare_workers(executor)
    t0 = time.perf_counter()
    mu_min = settings.transmission_bound if settings.drivable else None
    plans = plan_starts(task, starts, seed, initial, mu_min)
    t_starts = time.perf_counter() - t0
    if progress is not None:
        progress(f"{len(plans)} starts planned in {t_starts:.3f} s (each drawn by the process that evolves "
                 f"it); evolving on {executor.name}")
    jobs = [_Job(plan=plan, targets=task.poses, metric=task.metric, settings=settings, scale=task.scale,
                 ordered=task.ordered, max_iterations=max_iterations, tolerance=float(tolerance),
                 check_derivatives=check_derivatives, driver=task.driver)
            for plan in plans]
    t1 = time.perf_counter()
    outcomes = executor.run(_run_start, jobs, on_done=_reporter(progress, len(jobs)) if progress else None)
    t_evolve = time.perf_counter() - t1
    # a start whose worker process died (even after the executor's retries) is dropped and counted;
    # any other failure is a bug and is raised as it is
    lost = [k for k, o in enumerate(outcomes) if not o.ok and isinstance(o.exception, WorkerLost)]
    for o in outcomes:
        if not o.ok and not isinstance(o.exception, WorkerLost):
            raise o.exception if o.exception is not None else RuntimeError(o.error)
    results: list[Candidate] = [o.value for o in outcomes if o.ok]
    if not results:
        raise WorkerLost(f"every one of the {len(jobs)} starts lost its worker process")
    if lost and progress is not None:
        progress(f"{len(lost)} start(s) lost their worker process and were dropped: {lost}")
    ranked = sorted(results, key=_rank)
    best: list[Candidate] = []
    for c in ranked:
        if len(best) >= keep:
            break
        if not any(_same(c.fourbar, b.fourbar, DISTINCT_TOL * task.scale) for b in best):
            best.append(c)
    top = best[0]
    if progress is not None:
        progress(f"best: start {top.index}, metric RMS {top.errors.metric_rms:.4g}, position RMS "
                 f"{top.errors.position_rms:.4g}")
    timings = {"starts": t_starts, "compile": t_compile, "evolution": t_evolve,
               "total": time.perf_counter() - t0,
               "per_start": [c.seconds for c in results],
               "iterations": [c.result.iterations for c in results], "lost_starts": lost,
               "rejected_starts": sum(c.rejected for c in results)}
    return SynthesisResult(fourbar=top.fourbar, closest=top.closest, errors=top.errors, status=top.status,
                           history=top.history, feasible=top.feasible, candidates=tuple(best),
                           all=tuple(results), timings=timings)


class StartLine(str):
    """A progress line saying that a start ended: the text, the ``candidate`` it gave, and ``done`` of
    ``total`` starts ended so far, ``best`` the best candidate among them (a display may draw a bar
    from these)."""

    candidate: Candidate
    done: int
    total: int
    best: Candidate

    def __new__(cls, text: str, candidate: Candidate, done: int, total: int, best: Candidate) -> StartLine:
        line = super().__new__(cls, text)
        line.candidate, line.done, line.total, line.best = candidate, done, total, best
        return line


def _reporter(progress: Callable[[str], None], total: int) -> Callable[[int, Outcome], None]:
    """The executor's ``on_done``: a :class:`StartLine` as each start ends (in the order they end)."""
    done = 0
    best: Candidate | None = None  # the first of the best ranked so far (as min over them)

    def on_done(i: int, o: Outcome) -> None:
        nonlocal done, best
        if not o.ok:
            progress(f"start {i}: {o.error}")
            return
        c: Candidate = o.value
        done += 1
        if best is None or _rank(c) < _rank(best):
            best = c
        progress(StartLine(
            f"start {c.index} ({done}/{total}): {c.status} after {c.result.iterations} iterations, "
            f"metric RMS {c.errors.metric_rms:.4g}{'' if c.feasible else ' (infeasible)'}, "
            f"{c.seconds:.3f} s; best so far start {best.index}, metric RMS {best.errors.metric_rms:.4g}"
            f"{'' if best.feasible else ' (infeasible)'}", c, done, total, best))

    return on_done


def _rank(c: Candidate) -> tuple[bool, bool, float]:
    m = c.errors.metric_rms
    return (not c.feasible, not np.isfinite(m), m if np.isfinite(m) else np.inf)


def check_callers(*, penalties: Any = None, executor: Any = None, progress: Any = None) -> None:
    """:class:`InputError` unless ``penalties`` is a :class:`PenaltySettings`, ``executor`` an
    :class:`Executor` and ``progress`` a callable (each or None): the options that are objects, which
    would otherwise fail deep inside as an AttributeError."""
    if penalties is not None and not isinstance(penalties, PenaltySettings):
        raise InputError("penalties", "must be a PenaltySettings (PenaltySettings.off() for none, or "
                         "pipeline.penalties.default_settings)")
    if executor is not None and not all(callable(getattr(executor, m, None)) for m in ("run", "map")):
        raise InputError("executor", "must be an Executor (pipeline.executors.get_executor('serial'), "
                         "'processes' or 'dask')")
    if progress is not None and not callable(progress):
        raise InputError("progress", "must be a function of one line of text, or None")


def _check_int(v: Any, name: str, lo: int, hi: int | None) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        rng = f"an integer ≥ {lo}" + (f" and ≤ {hi}" if hi is not None else "")
        raise InputError(name, f"must be {rng}, not {v!r}")
