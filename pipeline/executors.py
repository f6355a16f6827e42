"""Executors for independent pieces of work (the starts of a multi-start, the tasks of a batch).

``get_executor("serial" | "processes" | "dask", scheduler=None, workers=None)`` returns an object with

* ``map(fn, items) -> list``: the results in the order of ``items``; the first failed item raises (its
  own exception, or :class:`WorkerLost` when its worker process died more often than the retries allow);
* ``run(fn, items, on_done=None) -> list[Outcome]``: never raises for an item; every item gets an
  :class:`Outcome` (value, or error text and exception), so a batch reports every task, none missing;
* ``close()`` (also a context manager): frees the process pool or the Dask client and local cluster.

Results never depend on the executor: every piece of work carries its own seed, and ``fn`` must be a
pure function of its item. For anything but serial, ``fn`` and the items must pickle: module-level
functions or :func:`functools.partial` of them (local processes use the standard pickle; Dask uses
cloudpickle, which also takes lambdas).

Fault tolerance. *Processes*: when a worker dies (``BrokenProcessPool``) the items without a result are
rerun in a fresh pool, up to ``retries`` more rounds; the last round runs each remaining item in a pool
of its own, so one item that keeps killing its worker is reported failed and cannot take the others down.
*Dask*: the scheduler reschedules the tasks of a dead worker (``distributed.scheduler.allowed-failures``
times, then ``KilledWorker``, reported as :class:`WorkerLost`); a task that raises is retried ``retries``
times (``client.map(..., retries=…)``).

Side work. ``side_calls(executor, prepare)`` gives an object that runs calls one after the other
(``submit(fn, *args, **kwargs)``, then ``results()``): for local processes in a process of its own,
started like the workers (:class:`SideProcess`), so that this process goes on meanwhile; for any other
executor here, in ``results()`` (:class:`InlineCalls`). A run draws its figures so while it simulates.

Dask is an optional extra (``pip install -e '.[dask]'``), imported only when a Dask executor is made.
``scheduler="local"`` starts a ``LocalCluster`` with one single-threaded worker process per core (closed
by ``close()``); any other value is the address of a running scheduler (``tcp://host:8786``).
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from .errors import InputError

EXECUTORS = ("serial", "processes", "dask")
#: The executor the command line uses when none is given.
DEFAULT_EXECUTOR = "processes"
#: Extra rounds (processes) or task retries (Dask) after a failure.
DEFAULT_RETRIES = 2
#: Times the Dask scheduler of a local cluster reschedules a task whose worker died.
DASK_ALLOWED_FAILURES = 3
#: Seconds between a worker process's checks that the process that started it is still alive.
PARENT_POLL_S = 1.0
#: Seconds to wait for a Dask scheduler to answer.
CONNECT_TIMEOUT_S = 10.0
#: How local processes are started: a fork server is safe next to threads (a Dask client, a GUI).
START_METHOD = "forkserver"
#: On Linux a pool may instead fork this process itself (:attr:`ProcessExecutor.fork`): the workers
#: start at once with everything it has loaded; used only while no other thread runs. (Its BLAS has
#: started by then, so WORKER_ENV does not reach it; the evolution's systems are below BLAS's threading
#: threshold.)
FORK = "fork"
DASK_HINT = "install with pip install -e '.[dask]'"
#: Environment of worker processes: one BLAS thread each (the parallelism is across processes; the
#: small least-squares systems of the evolution run many times slower on threads fighting over the
#: cores). Dask's nanny sets the same by default. Variables the user set are left alone.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class WorkerLost(RuntimeError):
    """The worker process running an item died (killed, out of memory) more often than retries allow."""


@dataclass(frozen=True, eq=False)
class Outcome:
    """What became of one item: ``value`` if ``ok``; otherwise ``error`` (one line: the exception type
    and message) and ``exception`` (the original exception, or :class:`WorkerLost`). ``attempts``
    counts how many times the item was started (``> 1`` after a retry)."""

    value: Any = None
    error: str = ""
    exception: BaseException | None = None
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return not self.error


def _failure(e: BaseException, attempts: int = 1) -> Outcome:
    text = f"{type(e).__name__}: {e}".strip().splitlines()[0] if str(e) else type(e).__name__
    return Outcome(error=text[:500], exception=e, attempts=attempts)


def _raise_first(outcomes: list[Outcome]) -> list[Any]:
    for o in outcomes:
        if not o.ok:
            assert o.exception is not None
            raise o.exception
    return [o.value for o in outcomes]


OnDone = Callable[[int, Outcome], None]


class Executor(Protocol):
    name: str

    @property
    def workers(self) -> int:
        """Processes (or threads) working at once; 1 for serial."""
        ...

    def __enter__(self) -> Any: ...

    def __exit__(self, *exc: object) -> None: ...

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]: ...

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any],
            on_done: OnDone | None = None) -> list[Outcome]: ...

    def close(self) -> None: ...

    def stop(self) -> None: ...


class _Base:
    name = "base"
    workers = 1

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        """``[fn(x) for x in items]`` on this executor; the first failure raises."""
        return _raise_first(self.run(fn, items))

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any],
            on_done: OnDone | None = None) -> list[Outcome]:
        raise NotImplementedError

    def close(self) -> None:
        """Free the executor's resources (idempotent)."""

    def stop(self) -> None:
        """End the work now, on an interrupt: what is queued is dropped and what runs is ended (local
        workers: :meth:`ProcessExecutor.stop`); by default the same as :meth:`close`."""
        self.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"


class SerialExecutor(_Base):
    """In this process, one item after the other."""

    name = "serial"

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any],
            on_done: OnDone | None = None) -> list[Outcome]:
        out = []
        for i, x in enumerate(items):
            try:
                o = Outcome(value=fn(x))
            except Exception as e:  # noqa: BLE001 - recorded in the outcome
                o = _failure(e)
            out.append(o)
            if on_done:
                on_done(i, o)
        return out


def _check_picklable(fn: Callable[..., Any]) -> None:
    try:
        pickle.dumps(fn)
    except (pickle.PicklingError, AttributeError, TypeError) as e:
        raise TypeError(f"the work function {fn!r} does not pickle, so it cannot run in another process: "
                        f"use a module-level function or functools.partial of one ({e})") from None


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (a zombie, dead but not yet reaped, counts as ended)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):  # PermissionError: the pid now is someone else's
        return True
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0] in ("Z", "X")
    except (OSError, IndexError):  # no /proc (not Linux): kill(pid, 0) is all we have
        return False


def _end_workers(procs: list[Any]) -> None:
    """End the worker processes (``multiprocessing`` processes) of a pool that are still alive after
    its shutdown: a Ctrl-C or a kill raised in its first ``submit`` between forking them and starting
    the thread that would stop them leaves them waiting on its queue, and the interpreter's exit would
    wait on them for ever. After a normal shutdown none is alive."""
    alive = [p for p in procs if p.is_alive()]
    for p in alive:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in alive:
        with contextlib.suppress(Exception):
            p.join(timeout=5.0)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Shut ``pool`` down without waiting: its queue dropped, its workers terminated and joined."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # (shutdown forgets them)
    with contextlib.suppress(RuntimeError):
        pool.shutdown(wait=False, cancel_futures=True)
    _end_workers(procs)


def _stop_now(_signum: int, _frame: Any) -> None:
    """SIGTERM in a task under :func:`ended_cleanly`: what the task left half-made is removed and the
    worker ends, here in the handler. (An exception raised from a handler is not sure to reach the
    task's own clean-up: C code on the way can swallow it, an ``abc`` subclass check during an import
    did, and the worker then ran on with the signal spent.)"""
    from .paths import remove_temporaries

    remove_temporaries()
    os._exit(128 + signal.SIGTERM)


@contextlib.contextmanager
def ended_cleanly() -> Iterator[None]:
    """In a worker process's main thread, while a task runs: SIGTERM (an executor's :meth:`stop`, a
    kill) removes the task's unfinished temporaries (:data:`pipeline.paths.TEMPORARIES`: a run's
    temporary folder, a file being written whole) and ends the worker with status ``128 + SIGTERM``.
    Elsewhere (this process's own main thread, a thread of a Dask worker) nothing changes."""
    if multiprocessing.parent_process() is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _stop_now)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


#: Signals held back while this process forks (:func:`_signals_held`).
HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_held_mask: set[int] | None = None  # the mask before the hold, while one is on


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Ctrl-C, SIGTERM and SIGHUP held back while this process forks (it forks only while no other
    thread runs, so holding them in this thread holds them for the process): a handler that raises
    (Ctrl-C's, :mod:`pipeline.cli`'s) would otherwise run inside the interpreter's at-fork hooks,
    which swallow the exception ("Exception ignored in _releaseLock"), and the interrupt would be lost
    (a run killed then went on to the end). The signal is delivered when the hold ends; a child starts
    with the mask as it was (:func:`_in_child`). Only for a fork without exec: a process exec'd
    inside the hold would keep the signals blocked (an exec keeps the mask; no at-fork hook runs)."""
    global _held_mask
    if threading.current_thread() is not threading.main_thread() or _held_mask is not None:
        yield
        return
    _held_mask = signal.pthread_sigmask(signal.SIG_BLOCK, HELD_SIGNALS)
    try:
        yield
    finally:
        mask, _held_mask = _held_mask, None
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


_CHILD_RESETS: list[Callable[[], None]] = []


def reset_in_children(fn: Callable[[], None]) -> None:
    """Have ``fn`` run in every child forked from this process, first thing, while the signals of a
    hold (:func:`_signals_held`) are still blocked: a handler it resets (:mod:`pipeline.cli`'s
    SIGTERM) is reset before a signal that arrived meanwhile is delivered. (An at-fork hook of one's
    own runs after this module's, which would deliver the signal to the inherited handler: raising
    inside the hooks, it would be ignored, and the child would not end.)"""
    if fn not in _CHILD_RESETS:
        _CHILD_RESETS.append(fn)


def _in_child() -> None:
    """At-fork hook in a child: :func:`reset_in_children`'s functions, then the mask as it was before
    the hold."""
    global _held_mask
    for fn in _CHILD_RESETS:
        with contextlib.suppress(Exception):
            fn()
    if _held_mask is not None:
        mask, _held_mask = _held_mask, None
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


os.register_at_fork(after_in_child=_in_child)


def _forks(pool: ProcessPoolExecutor) -> bool:
    """Whether ``pool``'s workers are forks of this process (not of the fork server)."""
    ctx = getattr(pool, "_mp_context", None)
    return ctx is not None and ctx.get_start_method() == FORK


def _held_if_forking(pool: ProcessPoolExecutor) -> contextlib.AbstractContextManager[None]:
    """:func:`_signals_held` for a pool whose workers are forks of this process, else nothing (a pool
    of the fork server: nothing is forked here, and the server itself must not start inside a hold)."""
    return _signals_held() if _forks(pool) else contextlib.nullcontext()


def _watch_parent(pid: int) -> None:
    """In a worker: exit when the process that made the pool is gone. A parent killed outright (SIGKILL)
    cannot shut its pool down, and its workers would wait on the task queue for ever (they hold its
    write end themselves), keeping the fork server alive too."""

    def watch() -> None:
        while not _gone(pid):
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="fourbar-parent-watch", daemon=True).start()


@contextlib.contextmanager
def _worker_environment() -> Iterator[None]:
    """:data:`WORKER_ENV` in ``os.environ`` (where the user set nothing) while worker processes start."""
    added = {k: v for k, v in WORKER_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def fork_is_safe() -> bool:
    """Whether this process may fork its workers: on Linux (macOS's system libraries do not survive a
    fork without exec, which is why Python spawns there) and while no other thread runs (a thread
    holding a lock at the fork would leave it held for ever in the child)."""
    return (sys.platform.startswith("linux") and FORK in multiprocessing.get_all_start_methods()
            and threading.active_count() == 1)


class ProcessExecutor(_Base):
    """Local worker processes, one per core by default; the pool lives until :meth:`close`."""

    name = "processes"

    def __init__(self, workers: int | None = None, retries: int = DEFAULT_RETRIES,
                 preload: tuple[str, ...] = ()) -> None:
        if workers is not None and workers < 1:
            raise InputError("workers", f"must be at least 1, not {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.retries = retries
        #: Modules the fork server imports once, before it forks the first worker: every worker then
        #: has them (and whatever their import loaded) at no cost of its own. Only the first pool of a
        #: process starts the fork server, so only the preload set before then counts.
        self.preload = tuple(preload)
        #: Start the workers by forking this process when no other thread runs in it (at the time a
        #: pool is made; otherwise, and where fork does not exist, through the fork server).
        self.fork = False
        self._pool: ProcessPoolExecutor | None = None

    def start(self) -> None:
        """Start the pool now (the fork server begins its preload while this process goes on; forked
        workers are made at once, before any thread of the pool's); it starts on first use otherwise."""
        if self._pool is None:
            pool = self._shared_pool()
            if _forks(pool):
                with _signals_held():
                    pool.submit(int)  # the first submission forks the workers

    def _new_pool(self, n: int) -> ProcessPoolExecutor:
        with self._server() as ctx:
            return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_watch_parent,
                                       initargs=(os.getpid(),))

    @contextlib.contextmanager
    def _server(self, fork: bool | None = None) -> Iterator[Any]:
        """The context that starts this executor's processes: this process forked (``fork``, by default
        :attr:`fork`, while no other thread runs), or the fork server running (started now with
        :attr:`preload` if it is not); :data:`WORKER_ENV` set while processes start."""
        method = FORK if (self.fork if fork is None else fork) and fork_is_safe() else START_METHOD
        ctx = multiprocessing.get_context(method)
        if method == FORK:  # a child would write out what this process still buffers
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
        # Held only around a fork of this process: a process exec'd meanwhile (the fork server) would
        # keep the mask for good, and so would every worker it forks (deaf to terminate()).
        held = _signals_held() if method == FORK else contextlib.nullcontext()
        with _worker_environment(), held:
            if method == "forkserver":
                from multiprocessing import forkserver

                if self.preload:
                    ctx.set_forkserver_preload(["__main__", *self.preload])  # type: ignore[attr-defined]
                forkserver.ensure_running()  # the server (and every worker it forks) gets the environment
            yield ctx

    def _shared_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = self._new_pool(self.workers)
        return self._pool

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())  # (shutdown forgets them)
        try:
            pool.shutdown(wait=True, cancel_futures=True)
        except RuntimeError:  # interrupted as it started: workers forked, its manager thread not started
            pass
        finally:
            _end_workers(procs)

    def stop(self) -> None:
        """End the pool without waiting for its items: the queued ones are dropped and the workers
        terminated (SIGTERM: a task run under :func:`ended_cleanly` removes what it had half-written
        first), then joined. :meth:`close` waits for the items already handed to the workers (a
        pool queues one more than it has workers), which for a batch's tasks is whole runs: an
        interrupted batch went on for seconds and finished runs its summary called interrupted. The
        next :meth:`run` makes a new pool."""
        pool, self._pool = self._pool, None
        if pool is not None:
            _stop_pool(pool)

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any],
            on_done: OnDone | None = None) -> list[Outcome]:
        items = list(items)
        if not items:
            return []
        _check_picklable(fn)
        results: dict[int, Outcome] = {}
        attempts = [0] * len(items)
        todo = list(range(len(items)))
        for round_ in range(self.retries + 1):
            if not todo:
                break
            last = round_ == self.retries and round_ > 0
            if last:  # isolate: each remaining item in a pool of its own
                for i in todo:
                    attempts[i] += 1
                    pool = self._new_pool(1)
                    try:
                        self._collect(pool, fn, items, [i], attempts, results, on_done)
                    except BaseException:  # an interrupt: the item is ended, not waited for
                        _stop_pool(pool)
                        raise
                    pool.shutdown(wait=True, cancel_futures=True)
                todo = [i for i in todo if i not in results]
                break
            for i in todo:
                attempts[i] += 1
            broken = self._collect(self._shared_pool(), fn, items, todo, attempts, results, on_done)
            if broken:
                self._pool.shutdown(wait=False, cancel_futures=True)  # type: ignore[union-attr]
                self._pool = None
            todo = [i for i in todo if i not in results]
        for i in todo:  # the worker died on every attempt
            o = _failure(WorkerLost(f"the worker process died {attempts[i]} times running item {i}"),
                         attempts[i])
            results[i] = o
            if on_done:
                on_done(i, o)
        return [results[i] for i in range(len(items))]

    @staticmethod
    def _collect(pool: ProcessPoolExecutor, fn: Callable[[Any], Any], items: list[Any], idx: list[int],
                 attempts: list[int], results: dict[int, Outcome], on_done: OnDone | None) -> bool:
        """Run ``items[idx]`` on ``pool``; store finished outcomes; return whether the pool broke."""
        try:
            with _held_if_forking(pool):  # (the first submission to a new pool starts its workers)
                futures: dict[Future[Any], int] = {pool.submit(fn, items[i]): i for i in idx}
        except BrokenProcessPool:
            return True
        broken = False
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                i = futures[f]
                try:
                    o = Outcome(value=f.result(), attempts=attempts[i])
                except BrokenProcessPool:
                    broken = True
                    continue
                except Exception as e:  # noqa: BLE001 - recorded in the outcome
                    o = _failure(e, attempts[i])
                results[i] = o
                if on_done:
                    on_done(i, o)
        return broken


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a side process, as its cause (the text is the
    traceback; :mod:`concurrent.futures` does the same for its workers)."""

    def __str__(self) -> str:
        return str(self.args[0])


def _side_main(conns: list[Any], prepare: Callable[[], Any] | None) -> None:
    """A side process: ``prepare()``, then one lane per connection of ``conns`` (:class:`SideProcess`):
    the first served here, each further one by a child forked from here after ``prepare`` (sharing
    what it loaded), which is killed when this process dies. Each call received on a lane is run and
    answered with ``(ok, value or exception, traceback text, seconds)``, until ``None`` or the end of
    the pipe (the process that made it is gone). Ctrl-C is left to that process, which ends this one."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    failed: BaseException | None = None
    if prepare is not None:
        try:
            prepare()
        except Exception as e:  # noqa: BLE001 - answered to every call
            failed = e
    children, parent = [], os.getpid()
    for k in range(1, len(conns)):
        pid = os.fork()
        if pid == 0:  # a lane of its own: only its end of the pipe open, dead with its parent
            _die_with_parent(parent)
            for j, c in enumerate(conns):
                if j != k:
                    c.close()
            try:
                _serve(conns[k], failed)
            finally:
                os._exit(0)
        conns[k].close()  # held by the child alone: its death ends the pipe in the parent process
        children.append(pid)
    _serve(conns[0], failed)
    for pid in children:  # told to end (or orphaned) like this lane: they end too
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, 0)


def _serve(conn: Any, failed: BaseException | None) -> None:
    """One lane of :func:`_side_main`."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        fn, args, kwargs = msg
        t0 = time.perf_counter()
        try:
            if failed is not None:
                raise failed
            ok, value, tb = True, fn(*args, **kwargs), ""
        except Exception as e:  # noqa: BLE001 - sent back and raised there
            ok, value, tb = False, e, traceback.format_exc()
        seconds = time.perf_counter() - t0
        try:
            conn.send((ok, value, tb, seconds))
        except (pickle.PicklingError, AttributeError, TypeError) as e:  # an unpicklable value or error
            conn.send((False, RuntimeError(f"the result of {fn!r} does not pickle: {e}"), tb, seconds))


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent (pid ``parent``) dies (Linux's
    ``PR_SET_PDEATHSIG``)."""
    import ctypes

    PR_SET_PDEATHSIG = 1
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # it died before the call: this process was adopted (by init or a
        os._exit(0)  # subreaper) already


class InlineCalls:
    """Calls run in this process, in order, when their results are asked for (the same interface as
    :class:`SideProcess`)."""

    def __init__(self) -> None:
        self._calls: list[tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]] = []
        #: Seconds the calls took.
        self.seconds = 0.0

    def start(self) -> None:
        """Nothing to start."""

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> int:
        """Send ``fn(*args, **kwargs)``; returns where its result will be in :meth:`results`."""
        self._calls.append((fn, args, kwargs))
        return len(self._calls) - 1

    def results(self) -> list[Any]:
        """Run the calls submitted since the last time, in order; their results (the first failure
        raises)."""
        calls, self._calls = self._calls, []
        out = []
        for fn, args, kwargs in calls:
            t0 = time.perf_counter()
            try:
                out.append(fn(*args, **kwargs))
            finally:
                self.seconds += time.perf_counter() - t0
        return out

    def close(self, stop: bool = False) -> None:
        """Forget the calls not run."""
        self._calls = []

    def __enter__(self) -> InlineCalls:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(stop=exc_type is not None)


class SideProcess(InlineCalls):
    """Calls run in a process of their own while this process goes on. The process is started like the
    workers of ``executor`` (forked from this process or from its fork server, which has the
    executor's preload, with :data:`WORKER_ENV`), by :meth:`start` or on the first call: start it
    after the executor's pool, so that the server has the preload; or, before anything is loaded for
    the workers, by :meth:`start_forked`. ``prepare`` (a picklable function) runs there first, e.g.
    imports that the calls need, while nothing is sent yet.

    ``lanes`` (Linux; one elsewhere) is how many calls may run at once: the side process forks a
    child per further lane once ``prepare`` has run (each child has what it loaded), and the calls
    are dealt to the lanes in turn; each lane runs its calls in the order they were submitted.

    :meth:`results` waits for every call submitted and returns their results in submission order;
    the first that failed raises its own exception (its traceback in the side process as the cause),
    and a lane that died raises :class:`WorkerLost`. :meth:`close` ends the process and its lanes (at
    once if calls are still running) and waits for it: after ``close()`` they write nothing more."""

    def __init__(self, executor: ProcessExecutor, prepare: Callable[[], Any] | None = None,
                 lanes: int = 1) -> None:
        super().__init__()
        if lanes < 1:
            raise InputError("lanes", f"must be at least 1, not {lanes}")
        self._executor = executor
        self._prepare = prepare
        self.lanes = lanes if sys.platform.startswith("linux") else 1
        self._process: Any = None
        self._conns: list[Any] = []
        self._order: list[int] = []  # the lane of each call not yet answered, in submission order
        self._submitted = 0

    def start(self, fork: bool | None = None) -> None:
        """Start the side process now (else on the first call): forked from this process if ``fork``
        (by default the executor's :attr:`ProcessExecutor.fork`) and no other thread runs, else from
        the executor's fork server."""
        if self._process is not None:
            return
        if self._prepare is not None:
            _check_picklable(self._prepare)
        with self._executor._server(fork) as ctx:
            pipes = [ctx.Pipe() for _ in range(self.lanes)]
            process = ctx.Process(target=_side_main, args=([there for _, there in pipes], self._prepare),
                                  name="fourbar-side", daemon=True)
            process.start()
            # recorded before a signal held meanwhile is raised, so that close() ends the process
            self._process, self._conns = process, [here for here, _ in pipes]
            for _, there in pipes:
                there.close()  # only the side process (or its lane) holds that end: its death ends the pipe

    def start_forked(self) -> bool:
        """Start the side process now by forking this process, if no other thread runs; whether it
        started. It can start before this process loads anything for its workers (the kernels): its
        ``prepare`` loads what its calls use. (With threads running it is left to :meth:`start`,
        so that a fork server is started once, with the workers' preload.)"""
        if self._process is None and fork_is_safe():
            self.start(fork=True)
        return self._process is not None

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> int:
        _check_picklable(fn)
        self.start()
        lane = self._submitted % self.lanes
        self._conns[lane].send((fn, args, kwargs))
        self._order.append(lane)
        self._submitted += 1
        return len(self._order) - 1

    def results(self) -> list[Any]:
        out = []
        while self._order:
            lane = self._order[0]
            try:
                ok, value, tb, seconds = self._conns[lane].recv()
            except (EOFError, OSError):
                self._process.join(PARENT_POLL_S)
                raise WorkerLost(f"the side process died (exit code {self._process.exitcode}; lane {lane}) "
                                 f"with {len(self._order)} call(s) unanswered") from None
            self._order.pop(0)
            self.seconds += seconds
            if not ok:
                value.__cause__ = _RemoteTraceback(tb)
                raise value
            out.append(value)
        return out

    def close(self, stop: bool = False) -> None:
        """End the side process: ``stop`` (or calls still running) terminates it (the kernel kills its
        lanes with it); else it and its lanes are told to end. Either way this returns when it has
        ended."""
        process, self._process = self._process, None
        if process is None:
            return
        if not (stop or self._order):  # idle: told to end, it ends at once (or after its prepare)
            for conn in self._conns:
                try:
                    conn.send(None)
                except OSError:  # the pipe is gone: so is that lane
                    pass
            process.join(PARENT_POLL_S)
        if process.is_alive():  # calls still running, or this process is failing: stop it
            process.terminate()
            process.join(PARENT_POLL_S)
            if process.is_alive():  # deaf to SIGTERM (a mask or handler of the user's): killed
                process.kill()
                process.join()
        for conn in self._conns:
            conn.close()
        self._order = []


def side_calls(executor: Executor, prepare: Callable[[], Any] | None = None, lanes: int = 1) -> InlineCalls:
    """Where side work of a run goes: a :class:`SideProcess` (of ``lanes``) next to the workers of
    local processes, else :class:`InlineCalls` here (``prepare`` is then left to the caller)."""
    if isinstance(executor, ProcessExecutor):
        return SideProcess(executor, prepare, lanes)
    return InlineCalls()


class DaskExecutor(_Base):
    """Dask distributed: ``scheduler="local"`` starts a ``LocalCluster`` (one single-threaded worker
    process per core, or ``workers``; ``processes=False`` keeps them as threads of this process, for
    tests); any other value is the address of a running scheduler. The client is made on first use."""

    name = "dask"

    def __init__(self, scheduler: str = "local", workers: int | None = None,
                 retries: int = DEFAULT_RETRIES, processes: bool = True,
                 connect_timeout: float = CONNECT_TIMEOUT_S) -> None:
        _import_dask()
        if not isinstance(scheduler, str) or not scheduler.strip():
            raise InputError("scheduler", "must be 'local' or a scheduler address such as tcp://host:8786")
        if workers is not None and workers < 1:
            raise InputError("workers", f"must be at least 1, not {workers}")
        if workers is not None and scheduler != "local":
            raise InputError("workers", "can only be set with scheduler 'local' (a running cluster has its "
                             "own workers)")
        self.scheduler = scheduler.strip()
        self.retries = retries
        self.processes = processes
        self.connect_timeout = connect_timeout
        self._requested = workers or os.cpu_count() or 1
        self._client: Any = None
        self._cluster: Any = None
        #: Worker addresses the work is restricted to (``None``: any worker), e.g. to time one worker.
        self.restrict: list[str] | None = None

    @property
    def workers(self) -> int:  # type: ignore[override]
        if self._client is None:
            return self._requested
        return max(1, sum(w.get("nthreads", 1) for w in self._client.scheduler_info()["workers"].values()))

    def worker_addresses(self) -> list[str]:
        """The addresses of the cluster's workers (sorted)."""
        return sorted(self.client.scheduler_info()["workers"])

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (started on first use)."""
        if self._client is None:
            self._start()
        return self._client

    def _start(self) -> None:
        import dask
        from distributed import Client, LocalCluster

        if self.scheduler == "local":
            with dask.config.set({"distributed.scheduler.allowed-failures": DASK_ALLOWED_FAILURES}):
                self._cluster = LocalCluster(n_workers=self._requested, threads_per_worker=1,
                                             processes=self.processes, dashboard_address=":0",
                                             silence_logs=50)
            self._client = Client(self._cluster)
            return
        try:
            self._client = Client(self.scheduler, timeout=self.connect_timeout)
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError("scheduler", f"cannot reach a Dask scheduler at {self.scheduler!r} ({e}); "
                             "start one with `dask scheduler` or use 'local'") from None

    def __enter__(self) -> DaskExecutor:
        """Connect (or start the local cluster) now, so a scheduler that does not answer is an
        :class:`InputError` before any work begins."""
        _ = self.client
        return self

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def run(self, fn: Callable[[Any], Any], items: Iterable[Any],
            on_done: OnDone | None = None) -> list[Outcome]:
        from distributed import as_completed

        items = list(items)
        if not items:
            return []
        client = self.client
        futures = client.map(fn, items, pure=False, retries=self.retries, workers=self.restrict)
        index = {f.key: i for i, f in enumerate(futures)}
        results: dict[int, Outcome] = {}
        for f in as_completed(futures):
            i = index[f.key]
            try:
                o = Outcome(value=f.result())
            except Exception as e:  # noqa: BLE001 - recorded in the outcome
                o = _dask_failure(e, i, 1)
            results[i] = o
            if on_done and not isinstance(o.exception, WorkerLost):  # lost ones are retried below
                on_done(i, o)
        for f in futures:
            f.release()
        # The scheduler blames every task a dead worker held, the innocent ones queued behind the culprit
        # too: give each lost item one more try on its own, so only an item that kills its worker fails.
        for i in [i for i in sorted(results) if isinstance(results[i].exception, WorkerLost)]:
            f = client.submit(fn, items[i], pure=False, retries=self.retries, workers=self.restrict)
            try:
                o = Outcome(value=f.result(), attempts=results[i].attempts + 1)
            except Exception as e:  # noqa: BLE001 - recorded in the outcome
                o = _dask_failure(e, i, results[i].attempts + 1)
            f.release()
            results[i] = o
            if on_done:
                on_done(i, o)
        return [results[i] for i in range(len(items))]


def _dask_failure(e: BaseException, i: int, attempts: int) -> Outcome:
    """``attempts`` counts the executor's submissions; the scheduler's own reschedulings after a worker
    died are not visible to the client."""
    from distributed import KilledWorker

    if isinstance(e, KilledWorker):
        return _failure(WorkerLost(f"the workers running item {i} died on every attempt"), attempts)
    return _failure(e, attempts)


def _import_dask() -> None:
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError:
        raise InputError("executor", f"dask needs the optional dask extra; {DASK_HINT}") from None


def get_executor(kind: str | None = "serial", scheduler: str | None = None,
                 workers: int | None = None, **options: Any) -> Executor:
    """An executor by name (``scheduler`` implies dask; dask without one starts a local cluster).

    ``workers``: processes for ``processes`` and a local Dask cluster (default: one per core).
    ``options``: ``retries`` for any but serial; ``processes`` (``False``: threads, for tests) and
    ``connect_timeout`` (seconds) for Dask.
    """
    if kind is None:
        kind = "dask" if scheduler is not None else DEFAULT_EXECUTOR
    if scheduler is not None and kind != "dask":
        raise InputError("scheduler", f"runs on Dask; it cannot be combined with --executor {kind}")
    if kind == "serial":
        if options:
            raise InputError("executor", f"serial takes no options ({', '.join(options)})")
        return SerialExecutor()
    if kind == "processes":
        return ProcessExecutor(workers, **options)
    if kind == "dask":
        return DaskExecutor(scheduler or "local", workers, **options)
    raise InputError("executor", f"must be one of {', '.join(EXECUTORS)}, not {kind!r}")


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor serial|processes|dask`` and ``--scheduler ADDRESS`` for a subcommand."""
    g = parser.add_argument_group("execution")
    g.add_argument("--executor", choices=EXECUTORS, default=None,
                   help=f"where independent work runs: in this process, in local processes (one per core; "
                   f"the default) or on Dask ({DASK_HINT})")
    g.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run on the Dask cluster at ADDRESS (tcp://host:8786; implies --executor dask), or "
                   "'local' to start a local Dask cluster with one worker per core")


def executor_from_args(args: argparse.Namespace) -> Executor:
    """The executor chosen by :func:`add_executor_arguments`'s options (the caller closes it)."""
    return get_executor(getattr(args, "executor", None), scheduler=getattr(args, "scheduler", None))


def describe(ex: Executor) -> str:
    """A short label: ``serial``, ``processes×2``, ``dask local×2``, ``dask tcp://…``."""
    if isinstance(ex, DaskExecutor):
        return f"dask {ex.scheduler}" + (f"×{ex._requested}" if ex.scheduler == "local" else "")
    if isinstance(ex, ProcessExecutor):
        return f"processes×{ex.workers}"
    return ex.name


def format_traceback(e: BaseException) -> str:
    """The traceback of ``e`` as text (for a batch's log)."""
    return "".join(traceback.format_exception(type(e), e, e.__traceback__))
