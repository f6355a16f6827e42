"""``fourbar batch TASK…``: run many tasks, one run directory each, and print the summary table.

Exit status: 0 if every task was verified defect-free, 1 if some finished unverified or failed (bad
task file, an exception, a worker that kept dying: each is a row of the table), 2 if the batch's own
arguments are bad (nothing is run then), 130 if interrupted, 143 or 129 if terminated by SIGTERM or
SIGHUP (the table of what finished is still printed and written in each case).
"""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any

from ..batch import BatchRow, check_batch_options, run_batch
from ..errors import InputError
from ..executors import add_executor_arguments, describe, executor_from_args
from ..report import dumps
from ..runner import DEFAULT_OUT, DEFAULT_SEED, DEFAULT_STARTS
from .run import _int_arg, task_path

#: Exit status of an interrupted batch (as for any interrupted command).
INTERRUPTED_EXIT = 130


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "batch",
        help="run many tasks (one run directory each) and summarise errors, defects and verdicts",
        description="Run `fourbar run` on every TASK, spread over the executor (local processes by "
        "default, or Dask), and write a summary table (CSV in the output folder, and printed). A task "
        "that fails is recorded and the others go on. Exit status 0: all verified; 1: some not; "
        "2: bad arguments.",
    )
    p.add_argument("tasks", nargs="+", metavar="TASK",
                   help="task files (JSON or TOML) or built-in task names")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                   help=f"folder that receives the run directories and the summary (default {DEFAULT_OUT}/)")
    p.add_argument("--starts", metavar="N", type=_int_arg("--starts"), default=None,
                   help=f"generated starts per task (default {DEFAULT_STARTS})")
    p.add_argument("--seed", metavar="S", type=_int_arg("--seed"), default=DEFAULT_SEED,
                   help=f"seed of every task's multi-start (default {DEFAULT_SEED})")
    p.add_argument("--no-penalties", action="store_true",
                   help="the plain evolution, without defect penalties")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout, nothing else")
    p.add_argument("--quiet", action="store_true", help="no progress lines and no summary table")
    add_executor_arguments(p)
    return p


def _num(x: float | None, fmt: str = ".3g") -> str:
    return "—" if x is None else format(x, fmt)


def table(rows: list[BatchRow]) -> list[str]:
    """The summary table as text lines."""
    head = ("task", "status", "pos RMS", "pos max", "ang max°", "defects", "verdict", "s",
            "run directory / reason")
    body = [(r.name or r.task, r.status, _num(r.position_rms), _num(r.position_max), _num(r.angle_max_deg),
             r.defects or "—", r.verdict or "—", f"{r.seconds:.1f}",
             (r.run_dir + (f"  ({r.reason})" if r.reason else "")) if r.run_dir else r.reason)
            for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head[:-1])]
    fmt = lambda cells: "  ".join(f"{c:<{w}}" for c, w in zip(cells, widths, strict=False))  # noqa: E731
    return [fmt(head) + "  " + head[-1]] + [fmt(b) + "  " + b[-1] for b in body]


def _resolve(arg: str) -> str:
    """A task file or built-in task name as a path; an unknown name stays as given (its row says so)."""
    try:
        return task_path(arg)
    except InputError:
        return arg


def run(args: argparse.Namespace) -> int:
    paths = [_resolve(t) for t in args.tasks]
    check_batch_options(paths, args.out, args.starts, args.seed)  # exit 2 before anything runs
    show = not args.quiet and not args.json

    def progress(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    with executor_from_args(args) as executor:
        if show:
            print(f"batch: {len(paths)} tasks on {describe(executor)}", file=sys.stderr, flush=True)
        result = run_batch(paths, out=args.out, starts=args.starts, seed=args.seed,
                           penalties=not args.no_penalties, executor=executor,
                           progress=progress if show else None)
    if args.json:
        print(dumps(result.to_json()))
    elif not args.quiet:
        print("\n".join(table(result.rows)))
        ok = sum(r.verified for r in result.rows)
        print(f"{ok}/{len(result.rows)} verified in {result.seconds:.1f} s; summary {result.csv_path}, "
              f"{result.index_path}")
    if result.interrupted:
        from . import terminated_by

        sig = terminated_by()
        if sig is not None:  # a kill or a hangup: the summary written, the status of the signal
            print(f"fourbar batch: terminated ({signal.Signals(sig).name})", file=sys.stderr)
            return 128 + sig
        print("fourbar batch: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT
    return result.exit_code


