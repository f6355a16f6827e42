"""Many tasks, one run directory each, and a summary table (the library form of ``fourbar batch``).

:func:`run_batch` runs :func:`pipeline.runner.execute` on every task. With more than one task the
*tasks* are the independent pieces of work spread over the executor (each task's own multi-start then
runs serially inside its worker: one level of parallelism is enough, and nested pools would fight over
the cores); a batch of one task spreads its *starts* instead. Results do not depend on the executor:
each task is run with the batch's seed.

Nothing is lost: a task whose input is bad, whose run raises, or whose worker process dies more often
than the executor retries is a row of the summary with its status (``bad input``, ``error``, ``lost``)
and the reason, and the other tasks go on. An interrupted batch (Ctrl-C) still writes its summary: the
tasks not finished are ``interrupted``. The summary is written as CSV (``batch-<time>.csv`` in the
output folder) and as ``index.html`` there (each task's row linked to its ``report.html``), and
returned as :class:`BatchRow` rows.

The task files are read and validated here, before anything is dispatched, and the workers get the
tasks themselves. On a remote Dask cluster (a scheduler address) the workers may not see this
machine's disk at all: each task then runs in a temporary folder on its worker, and the files of its
run directory come back with the result and are written here (under a hidden temporary name, renamed
when complete, as a local run).
"""

from __future__ import annotations

import csv
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from datetime import UTC, datetime
from functools import partial
from typing import Any

from .errors import InputError
from .executors import (
    DaskExecutor,
    Executor,
    Outcome,
    SerialExecutor,
    WorkerLost,
    ended_cleanly,
    get_executor,
)
from .html import INDEX_FILE, write_index
from .paths import make_folder, nearest_existing, output_file, writable_folder
from .task import Task, load_task

Progress = Callable[[str], None]

#: Statuses of a row besides the run statuses of :mod:`pipeline.report` (verified, defect,
#: inconclusive, failed): the task's input was bad, its run raised, or its worker kept dying.
BAD_INPUT = "bad input"
ERROR = "error"
LOST = "lost"
#: A task not finished when the batch was interrupted (Ctrl-C).
INTERRUPTED = "interrupted"


@dataclass(frozen=True)
class BatchRow:
    """One task of a batch: where it came from, how it ended, its errors, defects and verdict.

    ``status`` is a run status (``verified``, ``defect``, ``inconclusive``, ``failed``) or one of
    :data:`BAD_INPUT`, :data:`ERROR`, :data:`LOST`, :data:`INTERRUPTED`; ``exit_code`` the task's
    own (0 verified, 1 not, 2 bad input); errors in the task's length units and degrees (``None``
    when there was no result); ``defects`` the defects found (``"none"``, or e.g.
    ``"circuit branch"``); ``verdict`` the simulation's; ``reason`` why it is not verified;
    ``attempts`` how often it was started.
    """

    index: int
    task: str
    name: str = ""
    status: str = ERROR
    exit_code: int = 1
    metric_rms: float | None = None
    position_rms: float | None = None
    position_max: float | None = None
    angle_max_deg: float | None = None
    grashof: str = ""
    defects: str = ""
    verdict: str = ""
    seconds: float = 0.0
    attempts: int = 1
    run_dir: str = ""
    reason: str = ""

    @property
    def verified(self) -> bool:
        return self.exit_code == 0


#: Columns of the summary CSV that hold numbers (read back as numbers for the index).
NUMBER_COLUMNS = ("metric_rms", "position_rms", "position_max", "angle_max_deg", "seconds")
#: Columns of the summary CSV, in order.
COLUMNS = tuple(f.name for f in fields(BatchRow))


@dataclass(frozen=True)
class BatchResult:
    """Every task's row (in the order given), the CSV and the ``index.html`` written, and the batch's
    exit status: 0 if every task was verified, 1 otherwise."""

    rows: list[BatchRow]
    csv_path: str
    seconds: float
    index_path: str = ""

    @property
    def exit_code(self) -> int:
        return 0 if self.rows and all(r.verified for r in self.rows) else 1

    @property
    def interrupted(self) -> bool:
        """Whether the batch was interrupted (Ctrl-C) before every task ended."""
        return any(r.status == INTERRUPTED for r in self.rows)

    def to_json(self) -> dict[str, Any]:
        return {"exit_code": self.exit_code, "interrupted": self.interrupted, "csv": self.csv_path,
                "index": self.index_path, "seconds": self.seconds, "rows": [asdict(r) for r in self.rows]}


@dataclass(frozen=True)
class _Item:
    """A task as a piece of work (pickled to the worker)."""

    index: int
    task: str  # the path, as given (the row's label)
    spec: Task  # the task itself, read here: a remote worker need not see the file
    out: str
    starts: int | None
    seed: int
    penalties: bool
    ship: bool


def row_from_report(index: int, task: str, report: dict[str, Any], run_dir: str, seconds: float) -> BatchRow:
    """The summary row of a finished run's report."""
    e = report.get("errors") or {}
    d = report.get("defects") or {}
    found = [k for k in ("circuit", "branch", "order") if d.get(k)]
    sim = report.get("simulation") or {}
    return BatchRow(
        index=index, task=task, name=str((report.get("task") or {}).get("name", "")),
        status=str(report.get("status", "")), exit_code=int(report.get("exit_code", 1)),
        metric_rms=e.get("metric_rms"), position_rms=e.get("position_rms"),
        position_max=e.get("position_max"), angle_max_deg=e.get("angle_max_deg"),
        grashof=str(report.get("grashof") or ""),
        defects=" ".join(found) if found else ("none" if report.get("defects") is not None else ""),
        verdict=str(sim.get("verdict", "not simulated")), seconds=round(seconds, 3), run_dir=run_dir,
        reason="; ".join(report.get("reasons") or []))


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {text}"[:500] if not isinstance(e, InputError) else text[:500]


def _runner_execute() -> Callable[..., Any]:
    from .runner import execute

    return execute


def run_task(item: _Item, execute: Callable[..., Any] | None = None) -> tuple[BatchRow, Shipped | None]:
    """Run one task of a batch (in a worker): its row and, when ``item.ship``, its run directory
    (:class:`Shipped`). Never raises for the task's own trouble. A worker process stopped while it
    runs (SIGTERM: the batch was interrupted) removes the run's temporary folder and ends
    (:func:`pipeline.executors.ended_cleanly`)."""
    with ended_cleanly():
        return _run_task(item, execute)


def _run_task(item: _Item, execute: Callable[..., Any] | None) -> tuple[BatchRow, Shipped | None]:
    execute = execute or _runner_execute()
    t0 = time.perf_counter()
    out = tempfile.mkdtemp(prefix="fourbar-batch-") if item.ship else item.out
    try:
        try:
            outcome = execute(item.spec, out=out, starts=item.starts, seed=item.seed,
                              penalties=item.penalties, executor=SerialExecutor(), progress=None)
        except InputError as e:
            return BatchRow(item.index, item.task, item.spec.name, status=BAD_INPUT, exit_code=2,
                            reason=_one_line(e), seconds=round(time.perf_counter() - t0, 3)), None
        except Exception as e:  # noqa: BLE001 - one task's failure is its row; the batch goes on
            return BatchRow(item.index, item.task, item.spec.name, status=ERROR, exit_code=1,
                            reason=_one_line(e), seconds=round(time.perf_counter() - t0, 3)), None
        row = row_from_report(item.index, item.task, outcome.report, outcome.run_dir,
                              time.perf_counter() - t0)
        return row, (_read_tree(outcome.run_dir) if item.ship else None)
    finally:
        if item.ship:
            shutil.rmtree(out, ignore_errors=True)


@dataclass(frozen=True)
class Shipped:
    """A run directory sent back from a remote worker: its name and its files (relative path →
    content)."""

    name: str
    files: dict[str, bytes]


def _read_tree(root: str) -> Shipped:
    files: dict[str, bytes] = {}
    for dirpath, _, names in os.walk(root):
        for n in names:
            p = os.path.join(dirpath, n)
            with open(p, "rb") as fh:
                files[os.path.relpath(p, root)] = fh.read()
    return Shipped(os.path.basename(root), files)


def _write_tree(out: str, shipped: Shipped) -> str:
    """Write a shipped run directory under ``out`` (temporary name, then renamed); returns its path."""
    from .runner import TMP_PREFIX

    base = shipped.name
    tmp = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{base}-", dir=out)
    try:
        for rel, data in shipped.files.items():
            p = os.path.join(tmp, rel)
            os.makedirs(os.path.dirname(p), exist_ok=True)
            with open(p, "wb") as fh:
                fh.write(data)
        for k in range(1, 1000):
            dest = os.path.join(out, base if k == 1 else f"{base}-{k}")
            if not os.path.lexists(dest):
                os.rename(tmp, dest)
                return dest
        raise FileExistsError(f"no free run directory name for {base} in {out}")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def check_batch_options(tasks: Sequence[str], out: str, starts: int | None, seed: int) -> str:
    """Validate the batch's own arguments (raises :class:`InputError`); a bad task *file* is not an
    argument error but that task's row."""
    from .runner import check_options

    if not tasks:
        raise InputError("TASK", "give at least one task file")
    for t in tasks:
        if not isinstance(t, str) or not t:
            raise InputError("TASK", f"must be paths of task files, not {t!r}")
    folder = check_options(out, starts, seed)
    if os.path.isdir(os.path.join(folder, INDEX_FILE)):  # found after every run otherwise
        raise InputError("out", f"{os.path.join(folder, INDEX_FILE)} is a folder; the batch's index "
                         "goes there")
    # what the access test cannot tell (/proc, a read-only mount, an index linked nowhere), found by
    # trying, without making anything yet: files in the folder (or the ancestor it will be made in)
    writable_folder(nearest_existing(os.path.abspath(folder)), "out")
    if os.path.lexists(os.path.join(folder, INDEX_FILE)):
        output_file(os.path.join(folder, INDEX_FILE), "out")
    return folder


def run_batch(tasks: Sequence[str], *, out: str = "runs", starts: int | None = None, seed: int = 0,
              penalties: bool = True, executor: Executor | None = None, progress: Progress | None = None,
              execute: Callable[..., Any] | None = None) -> BatchResult:
    """Run every task of ``tasks`` (paths of task files) and write the summary CSV in ``out``.

    The task files are read here (a bad one is its row at once); ``executor`` spreads the tasks
    (default: local processes); ``progress(line)`` gets a line as each task ends; ``execute``
    replaces :func:`pipeline.runner.execute` (same signature; for tests; it must pickle). Raises
    :class:`InputError` only for bad batch arguments, before anything is written.
    """
    t0 = time.perf_counter()
    out = check_batch_options(tasks, out, starts, seed)
    make_folder(out, "--out")
    own = executor is None
    ex = get_executor("processes") if own else executor
    assert ex is not None
    try:
        rows = _run_rows(list(tasks), ex, out=out, starts=starts, seed=seed, penalties=penalties,
                         progress=progress, execute=execute)
    finally:
        if own:
            ex.close()
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    csv_path = _unique(os.path.join(out, f"batch-{stamp}.csv"))
    write_csv(csv_path, rows)
    index_path = write_index(os.path.join(out, INDEX_FILE), [asdict(r) for r in rows],
                             title=f"fourbar batch {stamp}", earlier=_earlier_batches(out, csv_path))
    return BatchResult(rows=rows, csv_path=csv_path, seconds=round(time.perf_counter() - t0, 3),
                       index_path=index_path)


def _run_rows(tasks: list[str], ex: Executor, *, out: str, starts: int | None, seed: int, penalties: bool,
              progress: Progress | None, execute: Callable[..., Any] | None) -> list[BatchRow]:
    ship = isinstance(ex, DaskExecutor) and ex.scheduler != "local"
    n = len(tasks)
    rows: dict[int, BatchRow] = {}
    specs: dict[int, Task] = {}
    for i, path in enumerate(tasks):  # read here: a bad file is its row at once, and nothing ships
        try:
            specs[i] = load_task(path)
        except InputError as e:
            rows[i] = BatchRow(i, path, status=BAD_INPUT, exit_code=2, reason=_one_line(e))
            if progress is not None:
                progress(f"{path}: bad input ({rows[i].reason})")
    if len(specs) == 1:  # spread the starts of the one task instead of the tasks
        (i, spec), = specs.items()
        rows[i] = _single(i, tasks[i], spec, ex, out=out, starts=starts, seed=seed, penalties=penalties,
                          progress=progress, execute=execute)
        return [rows[k] for k in range(n)]
    items = [_Item(i, tasks[i], spec, out, starts, seed, penalties, ship) for i, spec in specs.items()]
    done = len(rows)

    def on_done(i: int, o: Outcome) -> None:  # called once per item, with its final outcome
        nonlocal done
        done += 1
        row = _row_of(items[i], o)
        if o.ok and o.value[1] is not None:  # a run directory sent back from a remote worker
            row = replace(row, run_dir=_write_tree(out, o.value[1]))
        rows[items[i].index] = row
        if progress is not None:
            why = f" ({row.reason})" if row.reason and not row.verified else ""
            progress(f"[{done}/{n}] {row.name or row.task}: {row.status}{why}, {row.seconds:.1f} s")

    fn = partial(run_task, execute=execute) if execute is not None else run_task
    try:
        if items:
            ex.run(fn, items, on_done=on_done)
    except KeyboardInterrupt:  # the tasks not finished yet get their row; the summary is still written
        # the workers' tasks are ended now (what they half-wrote removed), not waited for: a task
        # queued or running must not finish a run directory after its row says "interrupted"
        ex.stop()
        for item in items:
            rows.setdefault(item.index, BatchRow(item.index, item.task, item.spec.name, status=INTERRUPTED,
                                                 exit_code=1,
                                                 reason="the batch was interrupted before this task ended"))
    return [rows[k] for k in range(n)]


def _row_of(item: _Item, o: Outcome) -> BatchRow:
    if not o.ok:
        return BatchRow(item.index, item.task, item.spec.name,
                        status=LOST if isinstance(o.exception, WorkerLost) else ERROR,
                        exit_code=1, reason=o.error, attempts=o.attempts)
    return replace(o.value[0], attempts=o.attempts)


def _single(index: int, task: str, spec: Task, ex: Executor, *, out: str, starts: int | None, seed: int,
            penalties: bool, progress: Progress | None, execute: Callable[..., Any] | None) -> BatchRow:
    execute = execute or _runner_execute()
    t0 = time.perf_counter()
    try:
        outcome = execute(spec, out=out, starts=starts, seed=seed, penalties=penalties, executor=ex,
                          progress=progress)
    except InputError as e:
        return BatchRow(index, task, spec.name, status=BAD_INPUT, exit_code=2, reason=_one_line(e),
                        seconds=round(time.perf_counter() - t0, 3))
    except Exception as e:  # noqa: BLE001 - recorded as the task's row
        return BatchRow(index, task, spec.name, status=ERROR, exit_code=1, reason=_one_line(e),
                        seconds=round(time.perf_counter() - t0, 3))
    except KeyboardInterrupt:
        return BatchRow(index, task, spec.name, status=INTERRUPTED, exit_code=1,
                        reason="the batch was interrupted before this task ended",
                        seconds=round(time.perf_counter() - t0, 3))
    return row_from_report(index, task, outcome.report, outcome.run_dir, time.perf_counter() - t0)


def _unique(path: str) -> str:
    stem, ext = os.path.splitext(path)
    k = 1
    while os.path.exists(path):
        k += 1
        path = f"{stem}-{k}{ext}"
    return path


def write_csv(path: str, rows: Sequence[BatchRow]) -> None:
    """The summary table as CSV (header :data:`COLUMNS`; empty cells for missing numbers)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow(["" if v is None else (f"{v:.6g}" if isinstance(v, float) else v)
                        for v in (getattr(r, c) for c in COLUMNS)])


def _earlier_batches(out: str, current: str) -> list[tuple[str, list[dict[str, Any]]]]:
    """The other batches' summaries in ``out`` (their ``batch-*.csv``), newest first, as ``(title,
    rows)`` for the index: numbers read back as numbers; a summary that cannot be read is left out."""
    found = []
    for name in sorted(os.listdir(out), reverse=True):
        p = os.path.join(out, name)
        if not (name.startswith("batch-") and name.endswith(".csv")) or os.path.samefile(p, current):
            continue
        try:
            rows = read_csv(p)
        except (OSError, UnicodeDecodeError, csv.Error):
            continue
        found.append((f"batch {name.removeprefix('batch-').removesuffix('.csv')} ({name})",
                      [{k: _number(v) if k in NUMBER_COLUMNS else v for k, v in r.items()} for r in rows]))
    return found


def _number(text: str | None) -> Any:
    try:
        return float(text) if text not in (None, "") else None
    except ValueError:
        return text


def read_csv(path: str) -> list[dict[str, str]]:
    """The rows of a summary CSV as dicts of text."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
