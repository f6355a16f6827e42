"""Executors for independent pieces of work (the starts of a multi-start, the tasks of a batch).

``get_executor("serial" | "processes" | "dask", scheduler=None)`` returns an object with
``map(fn, items) -> list`` (results in the order of ``items``; ``fn`` and items must pickle for
anything but serial). Results never depend on the executor: every piece of work carries its own seed.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol

from .errors import InputError

EXECUTORS = ("serial", "processes", "dask")


class Executor(Protocol):
    name: str

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]: ...


class SerialExecutor:
    name = "serial"

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        return [fn(x) for x in items]


class ProcessExecutor:
    """Local processes, one per core by default."""

    name = "processes"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        items = list(items)
        if len(items) <= 1 or self.workers == 1:
            return [fn(x) for x in items]
        with ProcessPoolExecutor(max_workers=min(self.workers, len(items))) as pool:
            return list(pool.map(fn, items))


def get_executor(kind: str = "serial", scheduler: str | None = None,
                 workers: int | None = None) -> Executor:
    """An executor by name (``scheduler`` implies dask)."""
    if scheduler is not None:
        kind = "dask"
    if kind == "serial":
        return SerialExecutor()
    if kind == "processes":
        return ProcessExecutor(workers)
    if kind == "dask":
        raise InputError("executor", "dask is not available yet")
    raise InputError("executor", f"must be one of {', '.join(EXECUTORS)}, not {kind!r}")
