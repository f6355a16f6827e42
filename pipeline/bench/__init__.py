"""Benchmarks: each module here runs the project and a named baseline side by side.

A benchmark module exposes ``run(quick: bool = False, progress=None) -> list[BenchLine]``;
``fourbar bench NAME`` prints its lines. Numbers come from the run, never from constants.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

#: Benchmark modules by name, in the order ``fourbar bench all`` runs them.
BENCHMARKS = ("closest", "synth", "sim", "mcap", "scaling", "html", "dynamics", "drivable", "exact", "run")
#: Benchmarks run only when named (they take minutes): ``fourbar bench fuzz``.
ON_REQUEST = ("fuzz",)


@dataclass(frozen=True)
class BenchLine:
    """One measured line: the project's number, the baseline's, and ``ratio = baseline / project``
    (how many times better the project is; for speed, how many times faster)."""

    name: str
    unit: str
    project: float
    baseline: float | None = None
    baseline_name: str = ""
    note: str = ""

    @property
    def ratio(self) -> float | None:
        if self.baseline is None or self.project == 0:
            return None
        return self.baseline / self.project

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["ratio"] = self.ratio
        return d


def best_time(fn: Callable[[], object], repeats: int) -> float:
    """The smallest wall time (s) of ``repeats`` calls of ``fn`` (the least disturbed run)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
