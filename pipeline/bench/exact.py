"""``fourbar bench exact``: exact tasks recovered by :func:`pipeline.synthesize`, and the Burmester
computation against a many-start root finder.

**Tasks.** For every Grashof type (and non-Grashof) random four-bars (:func:`random_fourbar`); on one
circuit a *drivable arc* (:func:`drivable_arc`): one assembly branch, no crank dead point, transmission
angle within ``[ARC_MU_DEG, 180° − ARC_MU_DEG]`` everywhere between the first and the last pose. A task
is ``n`` poses (``N_POSES``, 5 to 20) spread evenly in crank angle over a stretch of that arc of
``ARC_SPAN_DEG`` of crank motion, or, for a third of the tasks (*near-degenerate*), of only
``NEAR_SPAN_DEG`` (poses a few degrees of crank motion apart in all). Ordered tasks, default metric.

**Recovered**: :func:`pipeline.synthesize` with its defaults (8 starts, seed 0, the task's penalty
settings, i.e. the library default: drivable arcs with the transmission angle within [30°, 150°],
:data:`pipeline.penalties.DEFAULT_PENALTIES`) ends with every closest pose within
``RECOVER_TOL`` of the size of the generating four-bar in position and ``RECOVER_TOL`` rad in angle.
Also measured with :meth:`pipeline.penalties.PenaltySettings.off`.

**Burmester timing**: one :func:`pipeline.burmester.burmester` call (best of repetitions) on five
poses of each task, against ``scipy.optimize.least_squares`` (Levenberg–Marquardt, analytic Jacobian)
on the same five circle equations from ``BASELINE_STARTS`` starts (moving pivot drawn in a disc of
``BASELINE_DISC`` spreads, centre and radius from the circle fit), which also shows how many of the
exact dyads many starts find.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..burmester import burmester
from ..drivable import arcs
from ..fourbar import FourBar, Grashof, configuration, grashof, loops
from ..penalties import PenaltySettings
from ..starts import fit_dyads
from ..synthesis import Errors, synthesize
from ..task import Task, task_from_json
from . import BenchLine, best_time

#: Grashof types generated (with respect to the crank), and the link that is shortest for each.
SHORTEST = {Grashof.CRANK_ROCKER: "crank", Grashof.DOUBLE_CRANK: "ground",
            Grashof.DOUBLE_ROCKER: "coupler", Grashof.ROCKER_CRANK: "follower"}
KINDS = (*SHORTEST, Grashof.NON_GRASHOF)
#: Tasks per type (full, quick); a third of them near-degenerate.
PER_KIND = 12
PER_KIND_QUICK = 3
#: Poses per task.
N_POSES = (5, 20)
#: The drivable arc: transmission angle bounds (degrees) and the crank motion the poses span
#: (degrees), normal and near-degenerate.
ARC_MU_DEG = 40.0
ARC_SPAN_DEG = (30.0, 150.0)
NEAR_SPAN_DEG = (2.0, 5.0)
#: Samples of the loop parameter when looking for the arc.
ARC_SAMPLES = 4000
#: Recovery: pose errors within this fraction of the generating four-bar's size (and radians).
RECOVER_TOL = 1e-6
#: Grashof margin of the generated four-bars, at least this fraction of the total length.
MARGIN = 0.05
#: The root-finding baseline: starts, the disc they are drawn from (in spreads), and when a converged
#: root is exact (radial error, fraction of the spread).
BASELINE_STARTS = 64
BASELINE_DISC = 2.0
BASELINE_EXACT = 1e-9
REPEATS = 20


def random_fourbar(rng: np.random.Generator, kind: Grashof) -> FourBar:
    """A random four-bar of Grashof type ``kind`` (margin ≥ ``MARGIN`` of the total length), randomly
    placed with a random coupler frame."""
    names = ("ground", "crank", "coupler", "follower")
    while True:
        lens = dict(zip(names, rng.uniform(0.3, 3.0, 4), strict=True))
        if kind != Grashof.NON_GRASHOF:
            short = SHORTEST[kind]
            lens[short] = min(v for k, v in lens.items() if k != short) * rng.uniform(0.1, 0.9)
        A0 = rng.normal(size=2)
        ga, ca = rng.uniform(-np.pi, np.pi, 2)
        a = rng.normal(size=2)
        fb = FourBar(np.array([A0, A0 + lens["ground"] * np.array([np.cos(ga), np.sin(ga)])]),
                     np.array([a, a + lens["coupler"] * np.array([np.cos(ca), np.sin(ca)])]),
                     lens["crank"], lens["follower"])
        v = sorted(fb.lengths.values())
        if abs((v[1] + v[2]) - (v[0] + v[3])) >= MARGIN * sum(v) and grashof(fb) == kind and loops(fb):
            return fb


def drivable_arc(fb: FourBar, rng: np.random.Generator, span_deg: float
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """Crank angles and signs of a stretch of ``span_deg`` of crank motion on one drivable arc of
    ``fb`` (:func:`pipeline.drivable.arcs` with μ_min = ``ARC_MU_DEG``), dense (``(ARC_SAMPLES,)``
    each), drawn at random among the arcs long enough; None if the four-bar has none that long."""
    span = math.radians(span_deg)
    long_enough = [a for a in arcs(fb, math.radians(ARC_MU_DEG)) if a.hi - a.lo >= span]
    if not long_enough:
        return None
    a = long_enough[int(rng.integers(len(long_enough)))]
    start = a.lo + rng.uniform(0.0, (a.hi - a.lo) - span)
    phi = start + span * np.arange(ARC_SAMPLES) / (ARC_SAMPLES - 1)
    return phi, np.full(ARC_SAMPLES, a.sigma)


def exact_task(rng: np.random.Generator, kind: Grashof, near: bool) -> tuple[Task, FourBar]:
    """A random exact task of ``kind`` (module doc) and its generating four-bar."""
    while True:
        fb = random_fourbar(rng, kind)
        span = rng.uniform(*(NEAR_SPAN_DEG if near else ARC_SPAN_DEG))
        arc = drivable_arc(fb, rng, span)
        if arc is None:
            continue
        phi, sig = arc
        n = int(rng.integers(N_POSES[0], N_POSES[1] + 1))
        pick = np.linspace(0, len(phi) - 1, n).round().astype(int)
        cfg = configuration(fb, phi[pick], sig[pick])
        if np.all(cfg.valid):
            task = task_from_json({"name": f"exact-{kind}", "poses": cfg.pose.tolist(), "ordered": True})
            return task, fb


def recovered(fb: FourBar, errors: Errors) -> bool:
    """Whether the errors of a synthesis meet ``RECOVER_TOL`` (module doc)."""
    pos = float(errors.position_max)
    ang = float(np.radians(errors.angle_max_deg))
    return bool(pos <= RECOVER_TOL * fb.size and ang <= RECOVER_TOL)


def baseline_dyads(poses: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Exact dyads ``(m, c, r)`` found by ``scipy.optimize.least_squares`` from many starts (module
    doc), distinct."""
    from scipy.optimize import least_squares

    L = float(np.max(np.ptp(poses[:, :2], axis=0))) or 1.0
    r = BASELINE_DISC * L * np.sqrt(rng.uniform(size=BASELINE_STARTS))
    t = rng.uniform(0, 2 * np.pi, BASELINE_STARTS)
    piv = np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
    cen, rad, _ = fit_dyads(poses, piv)
    found: list[np.ndarray] = []
    R = np.stack([np.stack([np.cos(poses[:, 2]), -np.sin(poses[:, 2])], -1),
                  np.stack([np.sin(poses[:, 2]), np.cos(poses[:, 2])], -1)], -2)  # (5, 2, 2)

    def fun(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(R @ x[:2] + poses[:, :2] - x[2:4], axis=1) - x[4]

    def jac(x: np.ndarray) -> np.ndarray:  # analytic: d|w − c|/dm = uᵀR, /dc = −uᵀ, /dr = −1
        d = R @ x[:2] + poses[:, :2] - x[2:4]
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        return np.concatenate([np.einsum("ni,nij->nj", u, R), -u, -np.ones((len(u), 1))], axis=1)

    for m0, c0, r0 in zip(piv, cen, rad, strict=True):
        if not np.isfinite(r0):
            continue
        sol = least_squares(fun, np.r_[m0, c0, r0], jac=jac, method="lm")
        if np.max(np.abs(sol.fun)) <= BASELINE_EXACT * L and 0 < sol.x[4] < 1e6 * L:
            if all(np.linalg.norm(sol.x[:4] - f[:4]) > 1e-6 * L for f in found):
                found.append(sol.x)
    return found


@dataclass(frozen=True, eq=False)
class _Row:
    """One exact task of the benchmark and its outcome."""

    kind: Grashof
    near: bool
    task: Task
    fourbar: FourBar
    recovered: bool  # synthesize defaults
    recovered_off: bool  # PenaltySettings.off()
    seconds: float  # synthesize defaults


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    say = progress or (lambda s: None)
    rng = np.random.default_rng(12)
    per = PER_KIND_QUICK if quick else PER_KIND
    rows: list[_Row] = []
    off = PenaltySettings.off()
    for kind in KINDS:
        for k in range(per):
            near = k % 3 == 2
            task, fb = exact_task(rng, kind, near)
            t = time.perf_counter()
            res = synthesize(task)
            t_def = time.perf_counter() - t
            res_off = synthesize(task, penalties=off)
            rows.append(_Row(kind, near, task, fb, recovered(fb, res.errors), recovered(fb, res_off.errors),
                             t_def))
        mine = [r for r in rows if r.kind == kind]
        say(f"{kind}: {sum(r.recovered for r in mine)}/{per} recovered with the defaults, "
            f"{sum(r.recovered_off for r in mine)}/{per} with penalties off")
    n = len(rows)

    def share(sel: list[_Row], off_: bool = False) -> float:
        return 100.0 * sum(r.recovered_off if off_ else r.recovered for r in sel) / max(len(sel), 1)

    near_rows = [r for r in rows if r.near]
    by_kind = ", ".join(f"{k}: {sum(r.recovered for r in rows if r.kind == k)}/{per}" for k in KINDS)
    by_kind_off = ", ".join(f"{k}: {sum(r.recovered_off for r in rows if r.kind == k)}/{per}" for k in KINDS)
    lines = [
        BenchLine(f"exact tasks recovered to {RECOVER_TOL:g} of the size, synthesize defaults", "%",
                  share(rows), note=f"{n} tasks ({len(near_rows)} near-degenerate: {share(near_rows):.0f}% "
                  f"of those); {by_kind}; library default (drivable arcs, μ in [30°, 150°]) — target ≥ 99%"),
        BenchLine("exact tasks recovered, PenaltySettings.off()", "%", share(rows, True),
                  note=f"near-degenerate {share(near_rows, True):.0f}%; {by_kind_off}"),
        BenchLine("synthesize time per exact task (defaults, 8 starts, serial)", "s",
                  float(np.median([r.seconds for r in rows])),
                  note=f"max {max(r.seconds for r in rows):.2f} s"),
    ]
    # Burmester timing against the many-start root finder, on five poses of each task
    t_b, t_base, n_exact, n_base = [], [], 0, 0
    brng = np.random.default_rng(1)
    for r in rows[: (5 if quick else 15)]:
        idx = np.linspace(0, len(r.task.poses) - 1, 5).round().astype(int)
        q = r.task.poses[idx]
        bres = burmester(q)
        t_b.append(best_time(partial(burmester, q), REPEATS))
        t = time.perf_counter()
        found = baseline_dyads(q, brng)
        t_base.append(time.perf_counter() - t)
        n_exact += len(bres.dyads)
        n_base += sum(1 for d in bres.dyads
                      if any(np.linalg.norm(f[:2] - d.circle_point) < 1e-6 * bres.scale for f in found))
    tb, tbase = float(np.median(t_b)) * 1e6, float(np.median(t_base)) * 1e6
    lines.append(BenchLine("Burmester: one five-pose computation", "µs", tb, tbase,
                           f"scipy least_squares from {BASELINE_STARTS} starts",
                           note=f"median over {len(t_b)} tasks (best of {REPEATS} each); max "
                           f"{max(t_b) * 1e6:.0f} µs; bar ≤ 1000 µs "
                           f"{'met' if max(t_b) <= 1e-3 else 'NOT met'}"))
    lines.append(BenchLine("Burmester dyads found by the many-start baseline", "%",
                           100.0 * n_base / max(n_exact, 1), note=f"{n_base} of the {n_exact} exact dyads"))
    return lines
