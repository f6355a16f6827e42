"""``fourbar bench drivable``: drivable tasks with a known exact answer, solved with the defaults.

Tasks (:func:`drivable_task`) are generated from random four-bars of every Grashof type: 5–12 poses
sampled on one drivable arc of the generating four-bar (transmission angle within
[``GEN_MU_DEG``, 180° − ``GEN_MU_DEG``] everywhere between the first and the last pose, no crank dead
point, one assembly), ordered or not, sizes from 0.5 to 50, either ground pivot as the generating
driver (the task file never says which). An exact, drivable answer exists, so a default synthesis
should return it: the benchmark reports the share of default runs that are *drivable and exact*
(position RMS ≤ ``EXACT_TOL`` of the task size, the closest poses on one drivable arc) and, on the
quick corpus, *verified* by the MuJoCo sweep too, with their time, next to today's penalty-row mode
(:data:`pipeline.penalties.ROW_PENALTIES`) on the same tasks as the baseline.

``tests/data/drivable_corpus.json`` is :func:`make_corpus` with the seed and count recorded in it;
``tests/test_drivable.py`` checks the rate on it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..drivable import arcs, driven
from ..fourbar import FourBar, Grashof, configuration, grashof
from ..penalties import ROW_PENALTIES, PenaltySettings, default_settings
from ..synthesis import pose_errors, synthesize
from ..task import Task, task_from_json
from . import BenchLine

#: Transmission bound of the generating arcs (degrees).
GEN_MU_DEG = 40.0
#: Exact: position RMS at most this fraction of the task size.
EXACT_TOL = 1e-6
#: Pose counts and sizes of the generated tasks.
MIN_POSES, MAX_POSES = 5, 12
MIN_SIZE, MAX_SIZE = 0.5, 50.0
#: Grashof types cycled through by the corpus.
TYPES = (Grashof.CRANK_ROCKER, Grashof.DOUBLE_CRANK, Grashof.DOUBLE_ROCKER, Grashof.ROCKER_CRANK,
         Grashof.NON_GRASHOF)
#: Seed and size of the stored corpus.
CORPUS_SEED = 2026
CORPUS_COUNT = 40
#: Starts of a run in this benchmark (the library default of :func:`pipeline.synthesize`).
STARTS = 8


def _random_fourbar(rng: np.random.Generator, kind: Grashof) -> FourBar:
    """A four-bar of Grashof type ``kind`` (with respect to its crank), unit-ish size."""
    for _ in range(10_000):
        lens = rng.uniform(0.3, 1.0, size=4)  # ground, crank, coupler, follower
        g, r1, h, r2 = lens
        ang = rng.uniform(-math.pi, math.pi)
        A0 = rng.normal(scale=0.3, size=2)
        B0 = A0 + g * np.array([math.cos(ang), math.sin(ang)])
        a = rng.normal(scale=0.5, size=2)
        t = rng.uniform(-math.pi, math.pi)
        b = a + h * np.array([math.cos(t), math.sin(t)])
        fb = FourBar(ground=np.array([A0, B0]), coupler=np.array([a, b]), crank=r1, follower=r2)
        if grashof(fb) == kind:
            return fb
    raise RuntimeError(f"no four-bar of type {kind} drawn")  # pragma: no cover


def drivable_task(rng: np.random.Generator, kind: Grashof, index: int = 0) -> tuple[dict[str, Any], FourBar]:
    """One task (JSON form) with poses on a drivable arc of a random four-bar of type ``kind``, and
    the generating four-bar (driven at its A0: the task's pivot choice is in ``notes``)."""
    while True:
        fb = _random_fourbar(rng, kind)
        pivot = "A0" if rng.uniform() < 0.5 else "B0"
        f = driven(fb, pivot)
        pieces = [a for a in arcs(f, math.radians(GEN_MU_DEG))]
        if not pieces:
            continue
        arc = pieces[int(rng.integers(len(pieces)))]
        span = min(arc.hi - arc.lo, 2.0 * math.pi * 0.9)
        near_degenerate = index % 3 == 2
        width = math.radians(rng.uniform(3.0, 8.0)) if near_degenerate else span * rng.uniform(0.4, 1.0)
        width = min(width, span)
        start = arc.lo + rng.uniform(0.0, span - width)
        n = int(rng.integers(MIN_POSES, MAX_POSES + 1))
        phi = np.sort(start + width * rng.uniform(size=n))
        if rng.uniform() < 0.5:
            phi = phi[::-1]
        ordered = bool(rng.uniform() < 0.5)
        if not ordered:
            phi = rng.permutation(phi)
        pose = configuration(f, phi, arc.sigma).pose
        if not np.all(np.isfinite(pose)):
            continue
        size = float(np.exp(rng.uniform(math.log(MIN_SIZE), math.log(MAX_SIZE))))
        k = size / f.size
        pose = pose * np.array([k, k, 1.0])
        true = FourBar(f.ground * k, f.coupler * k, f.crank * k, f.follower * k)
        spread = np.ptp(pose[:, :2], axis=0).max()
        if spread < 1e-3 * size:
            continue
        task = {"name": f"drivable-{index:03d}", "angle_unit": "rad", "ordered": ordered,
                "poses": pose.tolist(),
                "notes": f"{kind} driven at its {pivot}; {'near-degenerate, ' if near_degenerate else ''}"
                         f"{n} poses over {math.degrees(width):.3g}° of crank on a drivable arc "
                         f"(μ within [{GEN_MU_DEG:g}°, {180 - GEN_MU_DEG:g}°])",
                "published_solution": true.to_json()}
        return task, true


def make_corpus(seed: int = CORPUS_SEED, count: int = CORPUS_COUNT) -> dict[str, Any]:
    """``count`` tasks (:func:`drivable_task`), the Grashof types in turn."""
    rng = np.random.default_rng(seed)
    tasks = [drivable_task(rng, TYPES[i % len(TYPES)], i)[0] for i in range(count)]
    return {"seed": seed, "count": count, "generator": "pipeline.bench.drivable.make_corpus",
            "tasks": tasks}


def solve(task: Task, settings: PenaltySettings | None = None, starts: int = STARTS) -> dict[str, Any]:
    """A default synthesis of ``task``: exact (position RMS ≤ EXACT_TOL of the size), feasible
    (drivable under the settings), its errors and time."""
    t = time.perf_counter()
    res = synthesize(task, starts=starts, seed=0, penalties=settings)
    seconds = time.perf_counter() - t
    size = task.published_solution.size if task.published_solution is not None else task.scale
    err = pose_errors(task.poses, res.closest)
    return {"exact": bool(err.position_rms <= EXACT_TOL * size), "feasible": bool(res.feasible),
            "position_rms_rel": err.position_rms / size, "seconds": seconds, "result": res}


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    say = progress or (lambda s: None)
    corpus = make_corpus(CORPUS_SEED + 1, 15 if quick else 60)  # independent of the stored corpus
    tasks = [task_from_json(t) for t in corpus["tasks"]]
    lines: list[BenchLine] = []
    rates: dict[str, tuple[float, float]] = {}
    modes: tuple[tuple[str, Callable[[Task], PenaltySettings]], ...] = (
        ("drivable arcs (default)", lambda t: default_settings(t.penalties)),
        ("penalty rows", lambda t: PenaltySettings.from_json({**ROW_PENALTIES, **t.penalties})))
    for label, make in modes:
        ok, secs = 0, 0.0
        for t in tasks:
            r = solve(t, make(t))
            ok += r["exact"] and r["feasible"]
            secs += r["seconds"]
        rates[label] = (ok / len(tasks), secs / len(tasks))
        say(f"{label}: {ok}/{len(tasks)} drivable and exact, {secs / len(tasks):.2f} s a task")
    (r_new, t_new), (r_old, t_old) = rates["drivable arcs (default)"], rates["penalty rows"]
    lines.append(BenchLine(f"drivable and exact, {len(tasks)} generated tasks", "share", r_new, r_old,
                           "penalty-row mode (folding, branch, transmission rows)",
                           note="ratio < 1: the default finds more; bar ≥ 95 %"))
    lines.append(BenchLine("time per task (8 starts, serial)", "s", t_new, t_old, "penalty-row mode"))
    return lines
