"""The numba kernels of the synthesis, compiled (or loaded from numba's on-disk cache) once per process,
before any worker process starts.

Where the install compiled them ahead of time (:mod:`pipeline.kernels`), the kernels are functions of
an extension module and there is nothing to compile or load here. Otherwise the kernels
(:func:`pipeline.closest._kernel` and ``_newton``, the row kernels of
:mod:`pipeline.evolution` and :mod:`pipeline.penalties`, the drivable arcs' :mod:`pipeline.drivable`)
are compiled on their first call and cached on
disk (``__pycache__`` next to their modules, or ``NUMBA_CACHE_DIR``); a later process loads them in a
fraction of a second. Left to themselves, the worker processes of a multi-start would all find the
cache empty after an install and compile the same kernels at once, each on its own core.
:func:`warm_up` calls every kernel once, through the code that uses it, on a small four-bar, so the
parent process fills the cache first; it runs once per process and reports through ``progress``
whether it had to compile (a first run after an install or a change of the kernels' source) and how
long that took. :func:`prepare_workers` then forks the workers from the parent, kernels loaded (or,
with other threads running, from a fork server that loads them from the cache once for all of them).
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import closest, drivable, evolution, kernels, penalties
from .executors import Executor, InlineCalls, ProcessExecutor, fork_is_safe
from .fourbar import FourBar, configuration
from .metric import Metric
from .se2 import to_affine

#: The kernels that :func:`warm_up` prepares (the ones called from Python; they compile their callees).
KERNELS: tuple[Any, ...] = (
    closest._kernel, evolution._rows_kernel, evolution._end_rows_kernel,
    penalties._following_kernel,
    penalties._folding_kernel, penalties._rows_kernel, drivable._arcs_closest_kernel, drivable._arcs_kernel,
)
#: A crank-rocker with its targets: every penalty group has active rows at its closest poses.
_FOURBAR = FourBar(ground=np.array([[0.0, 0.0], [1.0, 0.0]]), coupler=np.array([[0.0, 0.0], [0.8, 0.3]]),
                   crank=0.3, follower=0.9)
_TARGETS = np.array([[0.2, 0.6, 0.3], [0.5, 0.7, -0.2], [-0.1, 0.4, 0.8]])
#: Settings with every group on and wide zones (so that every kernel runs).
_ALL_GROUPS: dict[str, Any] = {
    "folding": {"offset": 0.5}, "transmission": {"min_deg": 60.0, "offset_deg": 25.0},
    "crank": {"offset": 0.5}, "branch": {"offset": 0.9}, "lengths": {"min": 0.5, "offset": 0.5},
}

#: The module a fork server of worker processes imports to load the kernels once for all its workers.
WORKER_PRELOAD = "pipeline.warm"
#: Modules that every start imports on its first call (the polish's least squares, about 0.2 s):
#: imported once before the workers start (:func:`import_worker_modules`), not once in each.
WORKER_MODULES = ("scipy.optimize",)

_done: float | None = None


def cached() -> bool:
    """Whether every kernel is compiled already: the extension module of :mod:`pipeline.kernels` is in
    use, or numba's cache has a current entry for each (an index written for this source)."""
    return kernels.ahead_of_time() or all(_has_cache(k) for k in KERNELS)


def _has_cache(kernel: Any) -> bool:
    try:
        return bool(kernel._cache._cache_file._load_index())  # empty when missing or stale
    except (AttributeError, OSError, EOFError):  # numba's internals moved, or an unreadable file
        return False


def compiled_signatures() -> int:
    """How many kernel signatures this process compiled rather than loaded from the cache (none with
    the extension module)."""
    if kernels.ahead_of_time():
        return 0
    return sum(sum(k.stats.cache_misses.values()) for k in KERNELS)


def warm_up(progress: Callable[[str], None] | None = None) -> float:
    """Compile or load every kernel in this process (module doc); the seconds it took (0 after the
    first call). ``progress`` gets a line before a compilation that the cache cannot spare, and one
    after it with the time taken."""
    global _done
    if _done is not None:
        return 0.0
    t0 = time.perf_counter()
    cold = not cached()
    if cold and progress is not None:
        progress("compiling the numerical kernels (the first run after an install or an update; "
                 "they are cached for later runs) …")
    helper = _start_helper() if cold else None  # the rows' kernels in a second process meanwhile
    _warm_poses()
    if helper is None or helper.wait() != 0:  # (a helper that failed: compile them here)
        _warm_rows()
    # everything loaded: one pass through the code that uses it
    evolution.evolve(_FOURBAR, _TARGETS, _metric(),
                     penalties=penalties.PenaltySettings.from_json(_ALL_GROUPS), max_iterations=2)
    evolution.evolve(_FOURBAR, _TARGETS, _metric(), penalties=penalties.default_settings({}),
                     max_iterations=2, ordered=True)
    _done = time.perf_counter() - t0
    if progress is not None and (cold or compiled_signatures()):
        progress(f"compiled the numerical kernels in {_done:.1f} s")
    return _done


def build_ahead_of_time(directory: str | None = None) -> str:
    """Compile the extension module of :mod:`pipeline.kernels` (the package's folder by default) from
    :data:`KERNELS` as numba compiles them, and write its record; the module's file name. The process
    must run numba's JIT (``FOURBAR_KERNELS=jit``, as the build backend sets it): every kernel is
    compiled or loaded here first, which gives each the signature the package calls it with."""
    if kernels.ahead_of_time():
        raise RuntimeError(f"this process runs the extension module's kernels: set {kernels.ENV}=jit")
    from numba.core import types, typing
    from numba.pycc import CC

    warm_up()  # (compiles what the cache lacks, some of it in a helper process)
    _warm_poses()  # every kernel loaded in this process, from the cache
    _warm_rows()
    cc = CC(kernels.MODULE)
    # this machine's CPU where the record can tell it from another (Linux's /proc/cpuinfo), else the
    # generic one of its architecture (a module that moves to another CPU of the same name still runs)
    cc.target_cpu = "host" if kernels.cpu_known() else ""
    cc.verbose = False
    signatures = {}
    for dispatcher in KERNELS:
        # one signature, or several that differ only in which arrays the callers passed read-only: the
        # module's function takes both, and an array that some signature has read-only is an input
        sigs = [o.signature for o in dispatcher.overloads.values()]
        plain = {tuple(kernels.writeable_type(a) for a in sig.args) for sig in sigs}
        if len(plain) != 1 or len({sig.return_type for sig in sigs}) != 1:
            raise RuntimeError(f"{dispatcher.__name__} has {len(plain)} signatures, not one")
        (args,) = plain
        readonly = [any(isinstance(sig.args[i], types.Array) and not sig.args[i].mutable for sig in sigs)
                    for i in range(len(args))]
        name = kernels.export_name(dispatcher.py_func)
        cc.export(name, typing.signature(sigs[0].return_type, *args))(kernels.caller(dispatcher, len(args)))
        signatures[name] = [kernels.argument_spec(a, ro) for a, ro in zip(args, readonly, strict=True)]
    here = os.path.dirname(os.path.abspath(kernels.__file__))
    return kernels.write_module(cc, directory or here, signatures)


def prepare_workers(executor: Executor, side: InlineCalls | None = None) -> None:
    """Start a process executor's workers now with the kernels and :data:`WORKER_MODULES` loaded:
    forked from this process once :func:`warm_up` has run here (and no other thread runs; they start
    at once), otherwise forked from a server that loads them (from the cache :func:`warm_up` filled)
    once for all of them. ``side`` (:func:`pipeline.executors.side_calls` of the executor), unless it
    started already (:meth:`pipeline.executors.SideProcess.start_forked`), is started first, the same
    way. Other executors start on first use."""
    if isinstance(executor, ProcessExecutor):
        executor.fork = _done is not None
        if executor.fork and fork_is_safe():  # (the fork server's preload imports them otherwise)
            import_worker_modules()
        if WORKER_PRELOAD not in executor.preload:
            executor.preload = (*executor.preload, WORKER_PRELOAD)
        if side is not None:  # before the pool, whose first submission starts a thread here
            side.start()
        executor.start()


def import_worker_modules() -> None:
    """Import :data:`WORKER_MODULES` here (before workers fork from this process or its fork server)."""
    for name in WORKER_MODULES:
        importlib.import_module(name)


def _metric() -> Metric:
    return Metric.from_points(np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]]))


def _warm_poses() -> None:
    """Compile (or load) the kernels of the closest poses: global, and on the drivable arcs (about half
    of the compiling; :func:`_warm_rows` is the other half)."""
    closest.closest_poses(_FOURBAR, _TARGETS, _metric())
    drivable.arcs(_FOURBAR, 0.5)
    drivable.arc_closest(_FOURBAR, _TARGETS, _metric(), 0.0, True)


def _warm_rows() -> None:
    """Compile (or load) the kernels of the evolution's rows (at the targets and at arc ends) and the
    penalties' rows."""
    m = _metric()
    cl = closest.closest_poses(_FOURBAR, _TARGETS, m) if _has_cache(closest._kernel) else _fake_closest()
    evolution.normal_rows(_FOURBAR, cl.pose, _TARGETS, m)
    penalties.penalty_rows(_FOURBAR, cl, penalties.PenaltySettings.from_json(_ALL_GROUPS), 1.0, metric=m)
    X = to_affine(cl.pose)
    evolution.end_rows(_FOURBAR, X, ["min"] * len(X), m.coords(X), m.L, np.linalg.inv(m.L).T, 0.5)


def _fake_closest() -> closest.ClosestPoses:
    """Closest poses of :data:`_FOURBAR` without the closest-pose kernel: configurations at three crank
    angles (the helper process compiles the rows' kernels only; their types are all that matters)."""
    phi = np.array([0.5, 1.5, 2.5])
    sig = np.ones(3)
    cfg = configuration(_FOURBAR, phi, sig)
    return closest.ClosestPoses(cfg.pose, phi, sig, np.zeros(3, dtype=np.int64), np.full(3, 0.1))


def _start_helper() -> subprocess.Popen[bytes] | None:
    """A second process that compiles the rows' kernels into the cache (:func:`_warm_rows`), with this
    process's package first on its path; ``None`` if it cannot be started."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    try:
        code = "from pipeline.compiled import _warm_rows; _warm_rows()"
        return subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    except OSError:
        return None
