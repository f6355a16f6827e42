"""``fourbar bench [NAME …]``: run the benchmarks, project and baseline side by side."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from typing import Any

from ..bench import BENCHMARKS, BenchLine


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks (project against a named baseline, with ratios)",
        description="Run benchmarks: " + ", ".join(BENCHMARKS) + " (default: all). Each line gives "
        "the project's number, the baseline's and their ratio (baseline / project).",
    )
    p.add_argument("names", nargs="*", metavar="NAME", help=f"benchmarks to run: {', '.join(BENCHMARKS)}")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    p.add_argument("--json", metavar="FILE", help="also write the numbers as JSON to FILE ('-' for stdout)")
    return p


def _fmt(x: float | None) -> str:
    if x is None:
        return "—"
    return f"{x:.4g}"


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError

    names = args.names or list(BENCHMARKS)
    for n in names:
        if n not in BENCHMARKS and n != "all":
            raise InputError("NAME", f"unknown benchmark {n!r}; choose from {', '.join(BENCHMARKS)}")
    if "all" in names:
        names = list(BENCHMARKS)
    out: dict[str, list[dict[str, Any]]] = {}
    to_stdout = args.json == "-"
    log = sys.stderr if to_stdout else sys.stdout
    for n in names:
        try:
            mod = importlib.import_module(f"pipeline.bench.{n}")
        except ModuleNotFoundError:
            print(f"[{n}] not available", file=log)
            continue
        t0 = time.perf_counter()
        print(f"[{n}] running …", file=log, flush=True)
        lines: list[BenchLine] = mod.run(quick=args.quick, progress=lambda s: print(f"  {s}", file=log,
                                                                                      flush=True))
        print(f"[{n}] {time.perf_counter() - t0:.1f} s", file=log)
        w = max([len(x.name) for x in lines] + [10])
        print(f"  {'benchmark':<{w}}  {'project':>11}  {'baseline':>11}  {'ratio':>8}  unit / baseline",
              file=log)
        for x in lines:
            base = f"{x.unit}" + (f"  vs {x.baseline_name}" if x.baseline_name else "")
            print(f"  {x.name:<{w}}  {_fmt(x.project):>11}  {_fmt(x.baseline):>11}  {_fmt(x.ratio):>8}  "
                  f"{base}" + (f"  ({x.note})" if x.note else ""), file=log)
        out[n] = [x.to_json() for x in lines]
    if args.json:
        text = json.dumps(out, indent=1)
        if to_stdout:
            print(text)
        else:
            with open(args.json, "w") as fh:
                fh.write(text + "\n")
    return 0
