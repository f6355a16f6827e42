"""fourbar: optimal four-bar motion synthesis by evolution, verified in MuJoCo.

Public API (stable names):

* :class:`FourBar` (``from_json`` / ``to_json``), :class:`Metric` (``from_points``),
  :func:`closest_poses`, :func:`load_task`, :func:`synthesize`.
"""

import os as _os

# The hot paths solve many tiny least-squares systems; a multi-threaded BLAS only adds contention
# there (measured: 21 ms against 1.0 ms per solve on the loaded 2-core machine). Takes effect when
# pipeline is imported before numpy (as by the `fourbar` command); an explicit setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

from typing import TYPE_CHECKING, Any  # noqa: E402

__version__ = "0.1.0"

#: The public names and the module each comes from, imported on first use (PEP 562): ``import
#: pipeline`` costs nothing (numpy, the compiled kernels and the rest load when a name is first
#: used), so that the ``fourbar`` command is handling Ctrl-C within milliseconds of its start
#: instead of after a quarter of a second of imports that would end in a traceback.
_EXPORTS = {
    "ClosestPoses": "closest", "closest_poses": "closest", "InputError": "errors", "FourBar": "fourbar",
    "Grashof": "fourbar", "grashof": "fourbar", "Metric": "metric", "Task": "task",
    "load_fourbar": "task", "load_task": "task",
}

if TYPE_CHECKING:
    from .closest import ClosestPoses, closest_poses
    from .errors import InputError
    from .fourbar import FourBar, Grashof, grashof
    from .metric import Metric
    from .task import Task, load_fourbar, load_task


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


def synthesize(task, **kwargs):  # type: ignore[no-untyped-def]
    """Multi-start synthesis of a four-bar for a task (:func:`pipeline.synthesis.synthesize`, imported
    on the first call so that ``import pipeline`` stays light)::

        synthesize(task, *, starts=8, seed=0, initial=None, penalties=None, executor=None,
                   max_iterations=100, tolerance=1e-13, keep=3, progress=None,
                   check_derivatives=False) -> SynthesisResult

    ``task`` a :class:`Task` (:func:`load_task`); ``starts`` evolutions (1 to 10000) seeded by
    ``seed``, from generated four-bars or from ``initial`` (a :class:`FourBar`) and its perturbations;
    ``penalties`` a :class:`pipeline.penalties.PenaltySettings` (default: the task's, in drivable
    mode); ``executor`` from :mod:`pipeline.executors` (default serial); ``keep`` distinct results
    returned as ``candidates``; ``progress(line)`` called with a line per stage. The result has
    ``fourbar``, ``closest``, ``errors``, ``status``, ``history``, ``feasible`` and ``candidates``.
    Bad arguments raise :class:`InputError`."""
    from .synthesis import synthesize as _synthesize

    return _synthesize(task, **kwargs)


__all__ = [
    "ClosestPoses",
    "FourBar",
    "Grashof",
    "InputError",
    "Metric",
    "closest_poses",
    "load_fourbar",
    "load_task",
    "synthesize",
    "Task",
    "grashof",
    "__version__",
]
