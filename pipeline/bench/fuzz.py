"""``fourbar bench fuzz``: the long fuzzing run of every input path (:mod:`pipeline.bench.fuzzing`).

For each path (task files as JSON and TOML, four-bar files, MCAP logs, command-line options) it runs
:data:`~pipeline.bench.fuzzing.BENCH_EXAMPLES` generated inputs (``--quick``:
:data:`~pipeline.bench.fuzzing.QUICK_EXAMPLES`; the environment variable ``FOURBAR_FUZZ_EXAMPLES``
sets another number) with the ``fourbar-fuzz-bench`` hypothesis profile, and reports how many were
tried, how they ended, and the broken promises: tracebacks, exit statuses other than 0/1/2, non-strict
JSON outputs, files left after exit 2 (all must be 0). Not in the default ``fourbar bench`` set (it
takes minutes); it needs hypothesis, which only the ``dev`` extra installs.
"""

from __future__ import annotations

import importlib
import os
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from ..errors import InputError
from . import BenchLine

#: Progress line every this many inputs of a path.
PROGRESS_EVERY = 1000


def _fuzzing() -> Any:
    try:
        fuzzing = importlib.import_module(f"{__package__}.fuzzing")
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] != "hypothesis":
            raise
        raise InputError("fuzz", "needs hypothesis, a dev dependency: pip install -e \".[dev]\"") from None
    return fuzzing


def examples_per_path(quick: bool) -> int:
    """Inputs per path: ``FOURBAR_FUZZ_EXAMPLES`` if set, else the bench's (or ``--quick``'s) number."""
    fz = _fuzzing()
    text = os.environ.get("FOURBAR_FUZZ_EXAMPLES")
    if text is None:
        return fz.QUICK_EXAMPLES if quick else fz.BENCH_EXAMPLES
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError("FOURBAR_FUZZ_EXAMPLES", f"must be a whole number ≥ 1, not {text!r}")
    return n


def run(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[BenchLine]:
    fz = _fuzzing()
    n = examples_per_path(quick)
    say = progress or (lambda _s: None)
    lines: list[BenchLine] = []
    for name, why in fz.unavailable().items():
        say(f"skipped: {why}")
        lines.append(BenchLine(f"fuzz: fourbar {name}", "skipped", 0, note=why))
    for path in fz.PATHS:
        outcome: Counter[str] = Counter()
        problems: Counter[str] = Counter()
        t0 = time.perf_counter()

        def on_result(res: Any, path: str = path, outcome: Counter[str] = outcome,
                      problems: Counter[str] = problems) -> None:
            kind = "skipped" if res.skipped else "stopped" if res.stopped else f"exit {res.code}"
            outcome[kind] += 1
            for p in res.problems:
                k = next((x for x in fz.PROBLEM_KINDS if p.startswith(x)), p.split(":")[0])
                if not problems[k]:
                    say(f"{path}: {k}: fourbar {' '.join(res.argv)}: {p[-400:]}")
                problems[k] += 1
            total = sum(outcome.values())
            if total % PROGRESS_EVERY == 0:
                say(f"{path}: {total}/{n} inputs, {sum(problems.values())} broken promises")

        fz.explore(path, n, on_result, profile=fz.BENCH_PROFILE)
        seconds = time.perf_counter() - t0
        tried = sum(v for k, v in outcome.items() if k != "skipped")
        ends = ", ".join(f"{k}: {v}" for k, v in sorted(outcome.items()))
        lines.append(BenchLine(f"fuzz {path}: inputs tried", "inputs", tried,
                               note=f"of {n} asked; {ends}; {seconds:.0f} s, "
                                    f"{1e3 * seconds / max(tried, 1):.1f} ms each"))
        for k in fz.PROBLEM_KINDS:
            lines.append(BenchLine(f"fuzz {path}: {k}", "count", problems[k]))
    return lines
