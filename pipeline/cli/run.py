"""``fourbar run [TASK]``: synthesize, analyse, simulate, log and draw one task (see :mod:`pipeline.runner`).

Exit status: 0 when the result is verified defect-free, 1 when the run finished but its result is
not (the report says why), 2 for bad input (nothing is written then).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from typing import Any, TextIO

from ..errors import InputError
from ..executors import add_executor_arguments, executor_from_args
from ..report import dumps
from ..runner import DEFAULT_OUT, DEFAULT_SEED, DEFAULT_STARTS, check_options, execute, penalty_settings
from ..synthesis import StartLine
from ..task import builtin_task_path, load_task

#: The task run when none is named.
DEFAULT_TASK = "hsieh2017-9"


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "run",
        help="synthesize a four-bar for a task, verify it in MuJoCo, write a run directory",
        description="Multi-start evolution (penalties on: one circuit, one branch, order kept for "
        "ordered tasks, transmission angle in [30°, 150°]), analysis, MJCF, MuJoCo simulation and "
        "verification, MCAP log, figures. Exit status 0: verified defect-free; 1: finished but not; "
        "2: bad input.",
    )
    p.add_argument("task", nargs="?", metavar="TASK",
                   help=f"a task file (JSON or TOML) or the name of a built-in task (default {DEFAULT_TASK})")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                   help=f"folder that receives the run directory (default {DEFAULT_OUT}/)")
    p.add_argument("--starts", metavar="N", type=_int_arg("--starts"), default=None,
                   help=f"number of generated starts (default {DEFAULT_STARTS})")
    p.add_argument("--seed", metavar="S", type=_int_arg("--seed"), default=DEFAULT_SEED,
                   help=f"seed of the multi-start (default {DEFAULT_SEED})")
    p.add_argument("--no-penalties", action="store_true",
                   help="the plain evolution of the seed paper, without defect penalties")
    p.add_argument("--json", action="store_true", help="print the report (JSON) on stdout, nothing else")
    p.add_argument("--quiet", action="store_true", help="no progress display and no summary")
    add_executor_arguments(p)
    return p


def _int_arg(name: str) -> Any:
    def parse(text: str) -> int:
        try:
            return int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a whole number, not {text!r}") from None

    return parse


def task_path(arg: str | None) -> str:
    """The task file for the TASK argument: a path, or the name of a built-in task."""
    if arg is None:
        return builtin_task_path(DEFAULT_TASK)
    if os.path.lexists(arg) or os.sep in arg or arg.endswith((".json", ".toml")):
        return arg
    try:
        return builtin_task_path(arg)
    except InputError as e:
        raise InputError("task", f"{arg} is neither a file nor a built-in task ({e})") from None


def run(args: argparse.Namespace) -> int:
    show = not args.quiet

    progress = ProgressDisplay(sys.stderr)
    task = load_task(task_path(args.task))  # bad input stops here, before anything is created
    check_options(args.out, args.starts, args.seed)
    penalty_settings(task, not args.no_penalties)
    try:
        with executor_from_args(args) as executor:
            outcome = execute(task, out=args.out, starts=args.starts, seed=args.seed,
                              penalties=not args.no_penalties, executor=executor,
                              progress=progress if show else None)
    finally:
        progress.close()
    if args.json:
        print(dumps(outcome.report))
    elif show:
        print("\n".join(summary(outcome.report, outcome.run_dir)))
    return outcome.exit_code


class ProgressDisplay:
    """Progress lines on a stream. On a terminal, a line with the same prefix (the text before its
    first digit or ``:``) as the one before replaces it in place (``simulate: step 1500/2000``), and
    the starts of the multi-start also draw a progress bar (tqdm) with the best result so far, each
    start's line printed above it as the start ends; elsewhere (a file, a pipe) every line is kept."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._prefix: str | None = None
        self._open = False  # a terminal line not yet ended
        self._bar: Any = None

    def __call__(self, line: str) -> None:
        if self.tty and isinstance(line, StartLine):
            self._start(line)
            return
        self._end_bar()
        if not self.tty:
            self.stream.write(f"  {line}\n")
        else:
            prefix = re.match(r"[^\d:]*", line).group(0).strip() or None  # type: ignore[union-attr]
            if self._open and prefix is not None and prefix == self._prefix:
                self.stream.write(f"\r\033[K  {line}")
            else:
                self.stream.write(("\n" if self._open else "") + f"  {line}")
            self._open, self._prefix = True, prefix
        self.stream.flush()

    def _start(self, line: StartLine) -> None:
        from tqdm import tqdm

        if self._bar is None:
            if self._open:
                self.stream.write("\n")
                self._open = False
            self._bar = tqdm(total=line.total, file=self.stream, unit="start", desc="  multi-start",
                             dynamic_ncols=True, leave=True)
        self._bar.write(f"  {line}", file=self.stream)
        self._bar.set_postfix_str(f"best metric RMS {line.best.errors.metric_rms:.4g}", refresh=False)
        self._bar.update(line.done - self._bar.n)

    def _end_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def close(self) -> None:
        self._end_bar()
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
        self._open = False


def number(x: Any, fmt: str = ".4g") -> str:
    """``x`` formatted, or a dash for a missing or non-finite value (the summaries of ``run`` and
    ``check``)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return format(x, fmt)


def range_text(drv: dict[str, Any]) -> str:
    """The working range and the transmission over it of a drivability record (report's ``drivable``
    or its ``on_arc``), for the summaries."""
    wr = drv.get("working_range_deg") or [None, None]
    mu = drv.get("transmission_over_range_deg") or {}
    return (f"working range {number(wr[0], '.1f')}° to {number(wr[1], '.1f')}°, transmission "
            f"{number(mu.get('min_deg'), '.1f')}°–{number(mu.get('max_deg'), '.1f')}° over it")


def drive_line(drv: dict[str, Any] | None, driver: dict[str, Any] | None) -> str:
    """One line: the driven pivot, whether the closest poses lie on one drivable arc, its working
    range and the transmission angle over it."""
    drv = drv or {}
    where = (driver or {}).get("position")
    pivot = (driver or {}).get("pivot", drv.get("driver", "A0"))
    head = f"  drive       crank at {pivot}" + (f" ({number(where[0])}, {number(where[1])})" if where else "")
    if not drv.get("drivable"):
        return head + f"; NOT drivable: {drv.get('reason') or 'unknown'}"
    other = drv.get("other_pivot") or {}
    return (head + f"; drivable, {range_text(drv)}"
            + (f"; driving B0 instead: metric RMS {number(other.get('metric_rms'))} at best"
               if other.get("drivable") else "; B0 not drivable"))


def summary(report: dict[str, Any], run_dir: str) -> list[str]:
    """The few lines ``fourbar run`` prints: errors with units, Grashof type, defects, verdict, files."""
    t = report.get("task") or {}
    units = t.get("units") or "length units"
    e = report.get("errors") or {}
    d = report.get("defects") or {}
    sim = report.get("simulation") or {}
    found = [k for k in ("circuit", "branch", "order") if d.get(k)]
    lines = [
        f"task {t.get('name')}: {t.get('poses')} poses; status {report.get('status')}",
        f"  errors      position RMS {number(e.get('position_rms'))}, max {number(e.get('position_max'))} "
        f"({units}); angle max {number(e.get('angle_max_deg'), '.3g')}°; "
        f"metric RMS {number(e.get('metric_rms'))}",
        f"  linkage     {report.get('grashof')}; defects: {', '.join(found) if found else 'none'}",
        drive_line(report.get("drivable"), report.get("driver")),
        f"  simulation  {sim.get('verdict', 'not run')}"
        + (f" ({sim.get('steps')} steps, max loop gap {number(sim.get('max_gap'), '.2g')})" if sim else ""),
    ]
    dyn = report.get("dynamics")
    if dyn is not None:
        what = (f"peak torque {number(dyn.get('torque_peak_Nm'))} N·m, peak power "
                f"{number(dyn.get('power_peak_W'))} W at {number(dyn.get('rpm'))} rpm")
        lines.append(f"  dynamics    {dyn.get('status')}: "
                     + (what if dyn.get("status") == "ok" else str(dyn.get("reason"))))
    if report.get("reasons"):
        lines.append(f"  why         {'; '.join(report['reasons'])}")
    lines.append(f"  files       {run_dir}/ ({', '.join(sorted((report.get('files') or {}).values()))})")
    return lines
