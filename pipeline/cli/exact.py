"""``fourbar exact TASK [--json] [--out DIR]``: every four-bar through five poses (Burmester).

With five poses, every real exact RR dyad through them (:func:`pipeline.burmester.burmester`) and every
four-bar from a pair of them (:func:`pipeline.burmester.exact_fourbars`), each with its Grashof type,
its defects and drivability at the five poses and its residual over all targets. With more poses the
five most spread (:func:`pipeline.burmester.most_spread`) are used and a warning on stderr names them.
``--json`` prints ``{"poses_used", "dyads", "solutions": [{"fourbar", "grashof", "defects",
"drivable", "residual"}]}`` (strict JSON); ``--out DIR`` writes ``exact.json`` (the same object) and
``burmester.png`` (the circle-point and centre-point curves with the Burmester points) into DIR.
Exit status 0 when at least one four-bar exists, 1 when none, 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from typing import Any

from ..burmester import ExactSynthesis, exact_fourbars, most_spread
from ..errors import InputError
from ..paths import about_storage, make_folder, missing_folders, output_folder, remove_empty, signals_deferred
from ..penalties import default_settings
from ..report import dumps, finite_or_null
from ..task import Task, load_task
from .run import task_path

#: File names written by ``--out``.
JSON_NAME = "exact.json"
FIGURE_NAME = "burmester.png"


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "exact",
        help="every four-bar through five poses exactly (Burmester points), with defects and drivability",
        description="Exact synthesis (Burmester theory): every real RR dyad through five poses of TASK "
        "(with more poses: the five most spread, named in a warning) and every four-bar from a pair of "
        "them, with its Grashof type, circuit/branch/order defects and drivability at the five poses "
        "(either ground pivot driven; transmission angle within the task's bound, by default [30°, 150°]) "
        "and its residual (metric "
        "RMS) over all the task's targets. Exit status 0: at least one four-bar; 1: none; 2: bad input.",
    )
    p.add_argument("task", metavar="TASK", help="a task file (JSON or TOML) or a built-in task name")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--out", metavar="DIR",
                   help=f"write {JSON_NAME} and {FIGURE_NAME} (the Burmester curves) into DIR")
    return p


def _check_out(out: str) -> None:
    """``out`` a folder that exists or can be made with its parents (as ``fourbar run --out``)."""
    output_folder(out, "--out")
    for name in (JSON_NAME, FIGURE_NAME):  # (a folder of that name: one file written, then a traceback)
        if os.path.isdir(os.path.join(out, name)):
            raise InputError("--out", f"{os.path.join(out, name)} is a folder; the file {name} goes there")


def _write(out: str, task: Task, ex: ExactSynthesis, text: str) -> None:
    """Both files, or none: written in a temporary folder beside ``out`` and moved in. A failure to
    write (a full disk) is :class:`InputError` on ``--out``, and a folder ``out`` made here is
    removed again."""
    from ..burmester_plot import plot_burmester

    made = missing_folders(out)
    tmp = ""
    try:
        with signals_deferred():
            tmp = make_folder(out, "--out", temporary=".tmp-exact-")
        with open(os.path.join(tmp, JSON_NAME), "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
        plot_burmester(os.path.join(tmp, FIGURE_NAME), task, ex)
        for name in (JSON_NAME, FIGURE_NAME):
            os.replace(os.path.join(tmp, name), os.path.join(out, name))
    except BaseException as e:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
        remove_empty(made)  # (only the empty ones: a file already moved in stays)
        if isinstance(e, OSError) and tmp and about_storage(e, inside=tmp):
            raise InputError("--out", f"cannot write in {out}: {e.strerror or e}") from None
        raise
    shutil.rmtree(tmp, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    task = load_task(task_path(args.task))
    n = len(task.poses)
    if n < 5:
        raise InputError("poses", f"has {n}; exact synthesis (Burmester) needs at least five poses")
    if args.out is not None:
        _check_out(args.out)
    default_settings(task.penalties)  # (bad penalties are bad input before anything is printed)
    idx = most_spread(task.poses, task.metric) if n > 5 else list(range(5))
    if n > 5:
        print(f"fourbar exact: warning: the task has {n} poses; using the five most spread: {idx}",
              file=sys.stderr)
    ex = exact_fourbars(task, idx)
    text = dumps(finite_or_null(ex.to_json()))
    if args.out is not None:
        _write(args.out, task, ex, text)
    if args.json:
        print(text)
    else:
        print(summary(task, ex))
        if args.out is not None:
            print(f"wrote {os.path.join(args.out, JSON_NAME)} and {os.path.join(args.out, FIGURE_NAME)}")
    return 0 if ex.solutions else 1


def summary(task: Task, ex: ExactSynthesis) -> str:
    """A readable account of an exact synthesis."""
    res = ex.burmester
    lines = [f"task {task.name}: poses {list(ex.indices)} of {len(task.poses)} used"
             f"{' (ordered)' if task.ordered else ''}",
             f"Burmester points: {len(res.dyads)} real revolute dyad(s), {len(res.sliders)} slider(s), "
             f"{res.complex_count} complex, {res.at_infinity} at infinity (status {res.status})"]
    lines += [f"  note: {n}" for n in res.notes]
    for k, d in enumerate(res.dyads):
        lines.append(f"  dyad {k}: circle point ({d.circle_point[0]:.6g}, {d.circle_point[1]:.6g}), centre "
                     f"point ({d.centre_point[0]:.6g}, {d.centre_point[1]:.6g}), radius {d.radius:.6g}")
    for sl in res.sliders:
        lines.append(f"  slider: circle point ({sl.circle_point[0]:.6g}, {sl.circle_point[1]:.6g}) on the "
                     f"line through ({sl.point[0]:.6g}, {sl.point[1]:.6g}) along ({sl.direction[0]:.4g}, "
                     f"{sl.direction[1]:.4g}) (not a revolute dyad)")
    lines.append(f"four-bars through the five poses: {len(ex.solutions)}")
    for k, s in enumerate(ex.solutions):
        df = s.analysis.defects
        bad = [name for name, v in (("circuit", df.circuit_defect), ("branch", df.branch_defect),
                                    ("order", df.order_defect)) if v]
        dr = s.drivability
        drive = ("drivable at ground[0] (the crank)" if dr.by_pivot[0] else "not drivable") + (
            "; also at ground[1]" if dr.by_pivot[0] and dr.by_pivot[1] else "")
        other = "" if s.residual_other is None else f", at the other targets {s.residual_other:.3g}"
        lines.append(f"  {k + 1}. dyads {s.pair[0]}+{s.pair[1]}, {s.grashof}: "
                     + (f"DEFECTIVE ({', '.join(bad)} defect)" if bad else "no defect")
                     + f"; {drive} [ground[0]: {dr.reasons[0]}; ground[1]: {dr.reasons[1]}]; residual "
                     f"(metric RMS, all targets) {s.residual:.3g}{other}")
        lines.append(f"     {dumps(s.fourbar.to_json(), compact=True)}")
    if not ex.solutions:
        lines.append("  none: fewer than two real revolute dyads")
    return "\n".join(lines)
