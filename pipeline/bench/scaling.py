"""Scaling: cost against the number of target poses, and speed-up from 1 to 2 workers.

* **Poses.** The closest poses and one evolution iteration on 10 … 1000 targets sampled (with noise)
  along a known crank-rocker's motion, timed in a worker process (one BLAS thread, as the executors'
  workers run) with every size in each round (the best of each kept). Each line gives the per-pose
  cost at one size against the per-pose cost at the smallest size (``ratio`` > 1: the fixed cost is
  spread over more poses); per operation, the exponent ``k`` of the log-log fit ``t ∝ nᵏ`` over the
  sizes from :data:`ASYMPTOTIC_FROM` poses up (1 = linear; the baseline is 1, so ``ratio = 1 / k``;
  the note gives it over all sizes) and the affine fit ``t = a + b n`` (``b``: the marginal cost of a
  pose). "One evolution iteration" is :func:`pipeline.evolution.evolve` with ``max_iterations=1``:
  the start's global closest poses, the rows of eq. (3), the least squares and the trial's closest
  poses (warm-started). One more line times the largest iteration in this process, with numpy's
  default BLAS threads, against the worker.
* **Workers.** The multi-start of :func:`pipeline.synthesize` on the built-in Hsieh task, with local
  processes and with a Dask ``LocalCluster``, on 1 and on 2 workers (``ratio`` = time on 1 worker /
  time on 2: the speed-up). Pools and clusters are started and warmed before the clock runs (the
  Dask 1-worker time restricts the work to one worker of a 2-worker cluster); the serial time is given
  for reference, and each line says whether the four-bar found is exactly the serial one. On a 2-core
  machine shared with other work the speed-up is at most 2 and noisy: it is reported as measured.
"""

from __future__ import annotations

import os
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
STARTS = 32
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


def interleaved_best(fns: list[Callable[[], Any]], budget: float, min_rounds: int) -> np.ndarray:
    """The fastest time of each of ``fns``, timed in rounds (one call of each per round, at least
    ``min_rounds``, until ``budget`` s are spent), so a burst of load elsewhere slows every size alike
    instead of one."""
    for fn in fns:
        fn()  # warm caches
    best = np.full(len(fns), np.inf)
    spent = 0.0
    k = 0
    while k < min_rounds or spent < budget:
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            dt = time.perf_counter() - t
            best[i] = min(best[i], dt)
            spent += dt
        k += 1
    return best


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


def _operations(start: FourBar, metric: Metric) -> dict[str, Callable[[np.ndarray], Any]]:
    from ..evolution import evolve

    return {
        "closest pose": lambda q: closest_poses(KNOWN, q, metric),
        "evolution iteration": lambda q: evolve(start, q, metric, max_iterations=1),
    }


def pose_times(sizes: tuple[int, ...], budget: float, rounds: int) -> dict[str, list[float]]:
    """Best times (s) of each operation at each size (module doc); a pure function of its arguments,
    so it can run in a worker process."""
    from ..starts import perturbed_start

    metric = Metric.from_points(np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]))
    rng = np.random.default_rng(SEED)
    start = perturbed_start(KNOWN, np.random.default_rng(SEED), 0.05)
    targets = [targets_along(KNOWN, n, rng) for n in sizes]
    return {op: interleaved_best([partial(fn, q) for q in targets], budget * len(sizes), rounds).tolist()
            for op, fn in _operations(start, metric).items()}


def pose_lines(quick: bool, progress: Progress) -> list[BenchLine]:
    """Per-pose costs and fits, measured in a worker process (one BLAS thread, as every executor's
    workers run), plus the evolution iteration at the largest size in this process (BLAS threads as
    numpy starts them) against it: on a loaded machine threads fighting over the cores cost much."""
    from ..executors import ProcessExecutor

    sizes = QUICK_SIZES if quick else SIZES
    budget = QUICK_BUDGET_S if quick else BUDGET_S
    rounds = QUICK_REPEATS if quick else MIN_REPEATS
    with ProcessExecutor(workers=1) as ex:
        times = ex.map(partial(pose_times, sizes, budget), [rounds])[0]
    here = pose_times((sizes[-1],), budget, rounds)["evolution iteration"][0]
    lines: list[BenchLine] = []
    n_arr = np.array(sizes, dtype=float)
    for op, tl in times.items():
        t = np.array(tl)
        if progress:
            progress(f"{op}: " + ", ".join(f"{n} poses {x * 1e3:.2f} ms"
                                           for n, x in zip(sizes, t, strict=True)))
        per = t / n_arr * 1e6
        for n, p, tn in zip(sizes, per, t, strict=True):
            lines.append(BenchLine(f"{op}: {n} poses", "µs/pose", float(p), float(per[0]),
                                   f"{sizes[0]} poses", note=f"{tn * 1e3:.3g} ms in all"))
        hi = n_arr >= ASYMPTOTIC_FROM
        k_hi = loglog_slope(n_arr[hi], t[hi])
        k_all = loglog_slope(n_arr, t)
        lines.append(BenchLine(f"{op}: log-log slope {ASYMPTOTIC_FROM}–{sizes[-1]}", "exponent", k_hi, 1.0,
                               "linear", note=f"t ∝ n^k; over {sizes[0]}–{sizes[-1]}: k = {k_all:.3f}"))
        fixed, marginal, dev = affine_fit(n_arr, t)
        lines.append(BenchLine(f"{op}: marginal cost (t = a + b·n)", "µs/pose", marginal * 1e6,
                               note=f"a = {fixed * 1e3:.3g} ms; the fit is within {dev:.0%} at every size"))
    worker = times["evolution iteration"][-1]
    lines.append(BenchLine(f"evolution iteration: {sizes[-1]} poses, in this process", "ms", here * 1e3,
                           worker * 1e3, "a worker (1 BLAS thread)",
                           note="OPENBLAS_NUM_THREADS=" + os.environ.get("OPENBLAS_NUM_THREADS", "unset")))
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
    from contextlib import ExitStack

    from ..executors import DaskExecutor, ProcessExecutor, SerialExecutor
    from ..task import builtin_task_path, load_task

    task = load_task(builtin_task_path("hsieh2017-9"))
    starts = QUICK_STARTS if quick else STARTS
    rounds = 1 if quick else 3
    lines: list[BenchLine] = []
    with ExitStack() as stack:
        # every configuration is alive at once and timed in rounds, so load elsewhere hits all alike
        configs: dict[tuple[str, int], Any] = {("serial", 1): SerialExecutor()}
        for w in (1, 2):
            ex = stack.enter_context(ProcessExecutor(workers=w))
            ex.map(_warm, range(2 * w))
            configs["processes", w] = ex
        try:
            import distributed  # noqa: F401
        except ImportError:
            lines.append(BenchLine("multi-start: dask", "s", float("nan"), note="dask extra not installed"))
        else:  # one cluster of 2 workers; the 1-worker time restricts the work to one of them
            dex = stack.enter_context(DaskExecutor("local", workers=2))
            dex.map(_warm, range(4))
            configs["dask LocalCluster", 1] = configs["dask LocalCluster", 2] = dex
        best: dict[tuple[str, int], float] = {}
        found: dict[tuple[str, int], list[dict[str, Any]]] = {}
        for _ in range(rounds):
            for (name, w), ex in configs.items():
                if isinstance(ex, DaskExecutor):
                    ex.restrict = ex.worker_addresses()[:w] if w == 1 else None
                t, res = _multistart(task, ex, starts)
                best[name, w] = min(best.get((name, w), np.inf), t)
                found.setdefault((name, w), []).append(res.fourbar.to_json())
                if progress:
                    progress(f"multi-start on {name}, {w} worker(s): {t:.2f} s")
                if name == "serial":
                    ref = res
    rms = ref.errors["metric_rms"] if isinstance(ref.errors, dict) else ref.errors.metric_rms
    lines.insert(0, BenchLine(f"multi-start ({starts} starts): serial", "s", best["serial", 1],
                              note=f"best metric RMS {rms:.4g}"))
    for name in dict.fromkeys(n for n, _ in configs if n != "serial"):
        same = all(f == ref.fourbar.to_json() for w in (1, 2) for f in found[name, w])
        lines.append(BenchLine(f"multi-start ({starts} starts): {name}, 2 workers", "s", best[name, 2],
                               best[name, 1], "1 worker",
                               note="same four-bar as serial" if same else "DIFFERENT four-bar from serial"))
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
