"""``fourbar bench [NAME …]``: run the benchmarks, project and baseline side by side.

Every benchmark module ``pipeline/bench/<name>.py`` of :data:`pipeline.bench.BENCHMARKS` is run (or
the ones named); each prints its lines: the project's number, the baseline's, and their ratio
(baseline / project). ``--json FILE`` writes the numbers with the machine they were measured on. A
benchmark that is not built yet is listed as not available; one that raises is reported and the
others still run (exit status 1 then).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import platform
import sys
import time
from datetime import UTC, datetime
from typing import Any

from ..bench import BENCHMARKS, ON_REQUEST, BenchLine
from ..errors import InputError
from ..paths import output_file
from ..report import dumps, write_json


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks (project against a named baseline, with ratios)",
        description="Run benchmarks: " + ", ".join(BENCHMARKS) + " (default: all; also, only when "
        "named: " + ", ".join(ON_REQUEST) + "). Each line gives "
        "the project's number, the baseline's and their ratio (baseline / project).",
    )
    p.add_argument("names", nargs="*", metavar="NAME",
                   help=f"benchmarks to run: {', '.join(BENCHMARKS + ON_REQUEST)}")
    p.add_argument("--quick", action="store_true", help="fewer repetitions and sizes (a smoke run)")
    p.add_argument("--json", metavar="FILE", help="also write the numbers as JSON to FILE ('-' for stdout)")
    return p


def _fmt(x: float | None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.4g}"




def machine() -> dict[str, Any]:
    """Where the numbers were measured."""
    import numpy

    return {"date": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"), "cpus": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(), "numpy": numpy.__version__}


def format_lines(lines: list[BenchLine]) -> list[str]:
    """The table of a benchmark's lines."""
    w = max([len(x.name) for x in lines] + [10])
    out = [f"  {'benchmark':<{w}}  {'project':>11}  {'baseline':>11}  {'ratio':>8}  unit / baseline"]
    for x in lines:
        base = f"{x.unit}" + (f"  vs {x.baseline_name}" if x.baseline_name else "")
        out.append(f"  {x.name:<{w}}  {_fmt(x.project):>11}  {_fmt(x.baseline):>11}  {_fmt(x.ratio):>8}  "
                   f"{base}" + (f"  ({x.note})" if x.note else ""))
    return out


def run(args: argparse.Namespace) -> int:
    names = args.names or list(BENCHMARKS)
    for n in names:
        if n not in BENCHMARKS and n not in ON_REQUEST and n != "all":
            raise InputError("NAME", f"unknown benchmark {n!r}; choose from "
                             f"{', '.join(BENCHMARKS + ON_REQUEST)}")
    if "all" in names:
        names = list(BENCHMARKS)
    names = list(dict.fromkeys(names))
    if args.json is not None and args.json != "-":
        output_file(args.json, "--json")
    out: dict[str, Any] = {"machine": machine(), "quick": bool(args.quick), "benchmarks": {}}
    to_stdout = args.json == "-"
    log = sys.stderr if to_stdout else sys.stdout
    status = 0
    for n in names:
        t0 = time.perf_counter()
        mod: Any
        try:
            mod = importlib.import_module(f"pipeline.bench.{n}")
        except Exception as e:  # noqa: BLE001 - a missing module is "not available", others fail below
            if isinstance(e, ModuleNotFoundError) and e.name == f"pipeline.bench.{n}":
                print(f"[{n}] not available", file=log)
                out["benchmarks"][n] = {"available": False}
                continue
            mod = e
        print(f"[{n}] running …", file=log, flush=True)
        try:
            if isinstance(mod, Exception):
                raise mod
            lines: list[BenchLine] = mod.run(quick=args.quick,
                                             progress=lambda s: print(f"  {s}", file=log, flush=True))
        except InputError:  # e.g. the fuzz bench without hypothesis: bad input, exit 2
            raise
        except Exception as e:  # noqa: BLE001 - one broken benchmark must not hide the others
            print(f"[{n}] failed: {type(e).__name__}: {e}", file=log, flush=True)
            out["benchmarks"][n] = {"available": True, "error": f"{type(e).__name__}: {e}"}
            status = 1
            continue
        seconds = time.perf_counter() - t0
        print(f"[{n}] {seconds:.1f} s", file=log)
        print("\n".join(format_lines(lines)), file=log, flush=True)
        out["benchmarks"][n] = {"available": True, "seconds": round(seconds, 3),
                                "lines": [x.to_json() for x in lines]}
    if args.json:
        if to_stdout:
            print(dumps(out))
        else:
            write_json(args.json, out)
    return status
