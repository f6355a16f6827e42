"""Benchmark: the batched global closest pose against the seed paper's approach.

The paper (§4) found each closest pose by a local constrained optimiser: here scipy's SLSQP on the pose
``(x, y, θ)`` with the two circle constraints ``|X(a) − A0|² = ρ1²``, ``|X(b) − B0|² = ρ2²`` as equality
constraints, the metric distance² as the objective, analytic gradients for both, started at the target
(plain scalar code, one target at a time). The project's :func:`pipeline.closest.closest_poses` handles
all targets of a four-bar in one call (a compiled kernel: its one-off compilation or load from the disk
cache is outside the timing).

Cases: the Hsieh (2017) 9-pose task with its published four-bar, and random four-bars of every Grashof
type with 10 targets each (near the motion, and farther off). Reported: microseconds per pose for both
and the ratio, and the distance comparison case by case. The baseline's answer is projected onto the
motion (the configuration at its crank angle and assembly sign), so that a constraint violation within
SLSQP's tolerance cannot count as a better distance.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import minimize

from ..bench import BenchLine
from ..closest import closest_poses
from ..fourbar import FourBar, configuration, grashof, loops
from ..metric import Metric
from ..se2 import Array
from ..task import builtin_task_path, load_task

#: The project is worse than the baseline on a case if its distance exceeds the baseline's by this
#: relative amount.
WORSE_TOL = 1e-9
#: SLSQP's tolerance on the objective (distance²) and its iteration limit.
SLSQP_FTOL = 1e-10
SLSQP_MAXITER = 200
#: A baseline answer whose circle constraints are off by more than this (times the size²) failed.
CONSTRAINT_TOL = 1e-6


def _random_cases(rng: np.random.Generator, count: int, targets: int) -> list[tuple[str, FourBar, Array]]:
    cases: list[tuple[str, FourBar, Array]] = []
    while len(cases) < count:
        g, r1, h, r2 = rng.uniform(0.3, 3.0, 4)
        A0 = rng.normal(size=2)
        ga, ca = rng.uniform(-np.pi, np.pi, 2)
        B0 = A0 + g * np.array([np.cos(ga), np.sin(ga)])
        a = rng.normal(size=2)
        b = a + h * np.array([np.cos(ca), np.sin(ca)])
        fb = FourBar(np.array([A0, B0]), np.array([a, b]), r1, r2)
        lp = loops(fb)
        if not lp:
            continue
        lo = lp[rng.integers(len(lp))]
        phi, sig = lo.crank(rng.uniform(size=targets))
        on = configuration(fb, phi, sig).pose
        scale = np.array([1e-3, 1e-2, 0.05, 0.1, 0.2, 0.3] * targets)[:targets, None]
        q = on + rng.normal(size=(targets, 3)) * np.array([fb.size, fb.size, 1.0]) * scale
        cases.append((str(grashof(fb)), fb, q))
    return cases


class _Slsqp:
    """The paper's approach for one four-bar and metric: SLSQP per target (analytic gradients)."""

    def __init__(self, fb: FourBar, metric: Metric) -> None:
        self.fb = fb
        self.M, self.J = metric.mass, metric.polar_moment
        self.cb = metric.barycenter.tolist()
        self.A0, self.B0 = fb.ground[0].tolist(), fb.ground[1].tolist()
        self.a, self.b = fb.coupler[0].tolist(), fb.coupler[1].tolist()
        self.r1, self.r2 = fb.crank, fb.follower

    def solve(self, target: Array) -> tuple[Array, bool]:
        M, J = self.M, self.J
        cx0, cy0 = self.cb
        tq = float(target[2])
        cqx = target[0] + math.cos(tq) * cx0 - math.sin(tq) * cy0
        cqy = target[1] + math.sin(tq) * cx0 + math.cos(tq) * cy0
        ctq, stq = math.cos(tq), math.sin(tq)

        def objective(p: Array) -> tuple[float, Array]:
            x, y, th = p
            c, s = math.cos(th), math.sin(th)
            dx = x + c * cx0 - s * cy0 - cqx
            dy = y + s * cx0 + c * cy0 - cqy
            er, ei = c - ctq, s - stq
            f = M * (dx * dx + dy * dy) + J * (er * er + ei * ei)
            dth = 2 * M * (dx * (-s * cx0 - c * cy0) + dy * (c * cx0 - s * cy0)) + 2 * J * (s * ctq - c * stq)
            return f, np.array([2 * M * dx, 2 * M * dy, dth])

        def pin(p: Array, m: list[float], P: list[float]) -> tuple[float, float, float, float]:
            x, y, th = p
            c, s = math.cos(th), math.sin(th)
            ex = x + c * m[0] - s * m[1] - P[0]
            ey = y + s * m[0] + c * m[1] - P[1]
            return ex, ey, -s * m[0] - c * m[1], c * m[0] - s * m[1]

        def cons(p: Array) -> Array:
            ex, ey, _, _ = pin(p, self.a, self.A0)
            fx, fy, _, _ = pin(p, self.b, self.B0)
            return np.array([ex * ex + ey * ey - self.r1**2, fx * fx + fy * fy - self.r2**2])

        def cons_jac(p: Array) -> Array:
            ex, ey, ux, uy = pin(p, self.a, self.A0)
            fx, fy, vx, vy = pin(p, self.b, self.B0)
            return np.array([[2 * ex, 2 * ey, 2 * (ex * ux + ey * uy)],
                             [2 * fx, 2 * fy, 2 * (fx * vx + fy * vy)]])

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(objective, np.asarray(target, dtype=float), jac=True, method="SLSQP",
                           constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
                           options={"ftol": SLSQP_FTOL, "maxiter": SLSQP_MAXITER})
        ok = bool(np.all(np.isfinite(res.x)))
        ok = ok and float(np.max(np.abs(cons(res.x)))) <= CONSTRAINT_TOL * self.fb.size**2
        return res.x, ok

    def on_motion(self, pose: Array) -> Array | None:
        """The configuration at the crank angle and assembly sign of a (nearly assembled) pose."""
        x, y, th = pose
        c, s = math.cos(th), math.sin(th)
        A = complex(x + c * self.a[0] - s * self.a[1], y + s * self.a[0] + c * self.a[1])
        B = complex(x + c * self.b[0] - s * self.b[1], y + s * self.b[0] + c * self.b[1])
        A0, B0 = complex(*self.A0), complex(*self.B0)
        phi = math.atan2((A - A0).imag, (A - A0).real)
        sig = 1.0 if ((B0 - A).conjugate() * (B - A)).imag >= 0 else -1.0
        cf = configuration(self.fb, np.array([phi]), np.array([sig]))
        return cf.pose[0] if bool(cf.valid[0]) else None


def _time_project(fb: FourBar, q: Array, metric: Metric, repeats: int) -> float:
    closest_poses(fb, q, metric)  # warm caches (the compiled kernel, the metric's constants, the sample grid)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        closest_poses(fb, q, metric)
        best = min(best, time.perf_counter() - t0)
    return best


def run(quick: bool = False, progress: Callable[[str], Any] | None = None) -> list[BenchLine]:
    """Project vs SLSQP on the Hsieh task and random four-bars (module doc)."""
    say = progress or (lambda s: None)
    rng = np.random.default_rng(20240917)
    task = load_task(builtin_task_path("hsieh2017-9"))
    assert task.published_solution is not None
    cases: list[tuple[str, FourBar, Array]] = [("hsieh2017-9", task.published_solution, task.poses)]
    cases += _random_cases(rng, 5 if quick else 20, 10)
    repeats = 5 if quick else 30

    t_proj = t_base = 0.0
    t_hsieh = (0.0, 0.0)
    poses = 0
    worse = better = failed = 0
    worst_diff = -math.inf
    for i, (kind, fb, q) in enumerate(cases):
        metric = task.metric if i == 0 else Metric.default_for(q)
        tp = _time_project(fb, q, metric, repeats)
        proj = closest_poses(fb, q, metric).distance
        base = _Slsqp(fb, metric)
        if i == 0:
            base.solve(q[0])  # warm up scipy
        t0 = time.perf_counter()
        answers = [base.solve(target) for target in q]
        tb = time.perf_counter() - t0
        dist_b = np.full(len(q), np.inf)
        for j, (pose, ok) in enumerate(answers):
            on = base.on_motion(pose) if ok else None
            if on is None:
                failed += 1
                continue
            dist_b[j] = float(metric.distance(on, q[j]))
        fin = np.isfinite(dist_b)
        diff = proj[fin] - dist_b[fin]
        if diff.size:
            worst_diff = max(worst_diff, float(diff.max()))
        worse += int(np.sum(diff > WORSE_TOL * np.maximum(dist_b[fin], 1e-300)))
        better += int(np.sum(diff < -WORSE_TOL * np.maximum(dist_b[fin], 1e-300)))
        t_proj += tp
        t_base += tb
        poses += len(q)
        if i == 0:
            t_hsieh = (tp / len(q), tb / len(q))
        say(f"case {i + 1}/{len(cases)} ({kind}, {len(q)} targets): project {tp / len(q) * 1e6:.1f} µs/pose, "
            f"SLSQP {tb / len(q) * 1e6:.0f} µs/pose")

    base_name = "scipy SLSQP per pose (paper §4)"
    return [
        BenchLine("closest pose, Hsieh task (9 poses)", "µs/pose", t_hsieh[0] * 1e6, t_hsieh[1] * 1e6,
                  base_name),
        BenchLine(f"closest pose, all {len(cases)} cases ({poses} poses)", "µs/pose", t_proj / poses * 1e6,
                  t_base / poses * 1e6, base_name, note="project: best of repeated batched calls"),
        BenchLine("worst distance difference, project − baseline", "distance", worst_diff, None, base_name,
                  note="≤ 0: never worse"),
        BenchLine("poses where the baseline is better by > 1e-9 rel", "poses", float(worse), None, base_name,
                  note="must be 0"),
        BenchLine("poses where the project found a better minimum", "poses", float(better), None, base_name,
                  note=f"the baseline failed on {failed} poses (constraints not met)"),
    ]
