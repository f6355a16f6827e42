"""Scaling: cost against the number of target poses, and speed-up from 1 to 2 workers.

* **Poses.** The closest poses and one evolution iteration on 10 … 1000 targets sampled (with noise)
  along a known crank-rocker's motion. Each line gives the per-pose cost at one size against the
  per-pose cost at the smallest size (``ratio`` > 1: the fixed cost is spread over more poses); a
  last line per operation gives the exponent ``k`` of the log-log fit ``t ∝ nᵏ`` over the sizes from
  :data:`ASYMPTOTIC_FROM` poses up (1 = linear; the baseline is 1, so ``ratio = 1 / k``) and over all
  sizes. "One evolution iteration" is :func:`pipeline.evolution.evolve` with ``max_iterations=1``:
  the start's global closest poses, the rows of eq. (3), the least squares and the trial's closest
  poses (warm-started).
* **Workers.** The multi-start of :func:`pipeline.synthesize` on the built-in Hsieh task, with local
  processes and with a Dask ``LocalCluster``, on 1 and on 2 workers (``ratio`` = time on 1 worker /
  time on 2: the speed-up). Pools and clusters are started and warmed before the clock runs (the
  Dask 1-worker time restricts the work to one worker of a 2-worker cluster); the serial time is given
  for reference, and each line says whether the four-bar found is exactly the serial one. On a 2-core
  machine shared with other work the speed-up is at most 2 and noisy: it is reported as measured.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from ..bench import BenchLine
from ..closest import closest_poses
from ..fourbar import FourBar, configuration, loops
from ..metric import Metric

Progress = Callable[[str], None] | None

#: Target-pose counts measured (``quick``: fewer).
SIZES = (10, 30, 100, 300, 1000)
QUICK_SIZES = (10, 100, 1000)
#: The exponent of the "asymptotic" fit uses the sizes from this many poses up.
ASYMPTOTIC_FROM = 100
#: Wall time spent per measurement (repeated until spent, best taken), and the fewest repeats.
BUDGET_S = 0.5
QUICK_BUDGET_S = 0.05
MIN_REPEATS = 3
QUICK_REPEATS = 1
#: Starts of the timed multi-start, and the seed.
STARTS = 16
QUICK_STARTS = 4
SEED = 0
#: Noise of the sampled targets (fraction of the crank length) so no target lies on the motion.
NOISE = 0.02

#: A crank-rocker (ground 4, crank 1.2, coupler 2.2, follower 3.1).
KNOWN = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.0]], "coupler": [[1.0, 0.5], [3.0, 1.5]],
                           "crank": 1.2, "follower": 3.1})


def targets_along(fb: FourBar, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` poses ``(n, 3)`` on the first circuit of ``fb``, with noise :data:`NOISE`."""
    phi, sig = loops(fb)[0].crank(np.sort(rng.uniform(0.0, 1.0, n)))
    p = configuration(fb, phi, sig).pose.copy()
    p[:, :2] += NOISE * fb.crank * rng.standard_normal((n, 2))
    p[:, 2] += NOISE * rng.standard_normal(n)
    return p


def best_time(fn: Callable[[], Any], budget: float, min_repeats: int) -> float:
    """The fastest of repeated calls of ``fn`` (at least ``min_repeats``, until ``budget`` s are spent)."""
    best = np.inf
    spent = 0.0
    k = 0
    while k < min_repeats or spent < budget:
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        best = min(best, dt)
        spent += dt
        k += 1
    return float(best)


def loglog_slope(n: np.ndarray, t: np.ndarray) -> float:
    """Exponent ``k`` of the least-squares fit ``log t = c + k log n``."""
    return float(np.polyfit(np.log(n), np.log(t), 1)[0])


def affine_fit(n: np.ndarray, t: np.ndarray) -> tuple[float, float, float]:
    """``t ≈ a + b n`` fitted in relative terms (weights ``1/t``): ``a``, ``b`` and the largest relative
    deviation of the fit from a measurement."""
    w = 1.0 / t
    A = np.column_stack([np.ones_like(n), n]) * w[:, None]
    a, b = np.linalg.lstsq(A, t * w, rcond=None)[0]
    return float(a), float(b), float(np.max(np.abs(a + b * n - t) / t))


def pose_lines(quick: bool, progress: Progress) -> list[BenchLine]:
    from ..evolution import evolve
    from ..starts import perturbed_start

    sizes = QUICK_SIZES if quick else SIZES
    budget = QUICK_BUDGET_S if quick else BUDGET_S
    reps = QUICK_REPEATS if quick else MIN_REPEATS
    metric = Metric.from_points(np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]))
    rng = np.random.default_rng(SEED)
    start = perturbed_start(KNOWN, np.random.default_rng(SEED), 0.05)
    ops: dict[str, Callable[[np.ndarray], Any]] = {
        "closest pose": lambda q: closest_poses(KNOWN, q, metric),
        "evolution iteration": lambda q: evolve(start, q, metric, max_iterations=1),
    }
    lines: list[BenchLine] = []
    for op, fn in ops.items():
        times = []
        for n in sizes:
            q = targets_along(KNOWN, n, rng)
            fn(q)  # warm caches
            times.append(best_time(partial(fn, q), budget, reps))
            if progress:
                progress(f"{op}: {n} poses {times[-1] * 1e3:.2f} ms")
        t = np.array(times)
        n_arr = np.array(sizes, dtype=float)
        per = t / n_arr * 1e6
        for n, p in zip(sizes, per, strict=True):
            lines.append(BenchLine(f"{op}: {n} poses", "µs/pose", float(p), float(per[0]),
                                   f"{sizes[0]} poses", note=f"{t[sizes.index(n)] * 1e3:.3g} ms in all"))
        hi = n_arr >= ASYMPTOTIC_FROM
        k_hi = loglog_slope(n_arr[hi], t[hi])
        k_all = loglog_slope(n_arr, t)
        lines.append(BenchLine(f"{op}: log-log slope {ASYMPTOTIC_FROM}–{sizes[-1]}", "exponent", k_hi, 1.0,
                               "linear", note=f"t ∝ n^k; over {sizes[0]}–{sizes[-1]}: k = {k_all:.3f}"))
        fixed, marginal, dev = affine_fit(n_arr, t)
        lines.append(BenchLine(f"{op}: marginal cost (t = a + b·n)", "µs/pose", marginal * 1e6,
                               note=f"a = {fixed * 1e3:.3g} ms; the fit is within {dev:.0%} at every size"))
    return lines


def _warm(x: int) -> int:
    """Import the synthesis in a worker (and keep it busy a moment so every worker starts)."""
    from .. import synthesis  # noqa: F401

    time.sleep(0.2)
    return x


def _multistart(task: Any, executor: Any, starts: int) -> tuple[float, Any]:
    from ..synthesis import synthesize

    t = time.perf_counter()
    res = synthesize(task, starts=starts, seed=SEED, executor=executor)
    return time.perf_counter() - t, res


def worker_lines(quick: bool, progress: Progress) -> list[BenchLine]:
    from ..executors import DaskExecutor, ProcessExecutor, SerialExecutor
    from ..task import builtin_task_path, load_task

    task = load_task(builtin_task_path("hsieh2017-9"))
    starts = QUICK_STARTS if quick else STARTS
    reps = 1 if quick else 3
    t_serial, ref = _multistart(task, SerialExecutor(), starts)
    t_serial = min([t_serial] + [_multistart(task, SerialExecutor(), starts)[0] for _ in range(reps - 1)])
    if progress:
        progress(f"multi-start serial: {t_serial:.2f} s")
    e = ref.errors
    rms = e["metric_rms"] if isinstance(e, dict) else e.metric_rms
    lines = [BenchLine(f"multi-start ({starts} starts): serial", "s", t_serial,
                       note=f"best metric RMS {rms:.4g}")]
    def timed(ex: Any, w: int) -> tuple[float, bool]:
        runs = [_multistart(task, ex, starts) for _ in range(reps)]
        if progress:
            progress(f"multi-start {ex.name}, {w} worker(s): {min(r[0] for r in runs):.2f} s")
        return min(r[0] for r in runs), all(r[1].fourbar.to_json() == ref.fourbar.to_json() for r in runs)

    results: dict[str, dict[int, tuple[float, bool]]] = {}
    for w in (1, 2):
        with ProcessExecutor(workers=w) as ex:
            ex.map(_warm, range(2 * w))
            results.setdefault("processes", {})[w] = timed(ex, w)
    try:
        import distributed  # noqa: F401
    except ImportError:
        lines.append(BenchLine("multi-start: dask", "s", float("nan"), note="dask extra not installed"))
    else:  # one cluster of 2 workers; the 1-worker time restricts the work to one of them
        with DaskExecutor("local", workers=2) as ex:
            ex.map(_warm, range(4))
            ex.restrict = ex.worker_addresses()[:1]
            one = timed(ex, 1)
            ex.restrict = None
            results["dask LocalCluster"] = {1: one, 2: timed(ex, 2)}
    for name, r in results.items():
        t = {w: r[w][0] for w in r}
        same = r[1][1] and r[2][1]
        lines.append(BenchLine(f"multi-start ({starts} starts): {name}, 2 workers", "s", t[2], t[1],
                               "1 worker", note=("same four-bar as serial" if same
                                                 else "DIFFERENT four-bar from serial")))
    return lines


def run(quick: bool = False, progress: Progress = None) -> list[BenchLine]:
    """The scaling lines (module doc)."""
    lines = pose_lines(quick, progress)
    try:
        import importlib

        importlib.import_module("pipeline.synthesis")
    except ModuleNotFoundError:
        lines.append(BenchLine("multi-start speed-up", "s", float("nan"),
                               note="pipeline.synthesis is missing"))
        return lines
    return lines + worker_lines(quick, progress)
