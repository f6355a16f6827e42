"""fourbar: optimal four-bar motion synthesis by evolution, verified in MuJoCo.

Public API (stable names):

* :class:`FourBar` (``from_json`` / ``to_json``), :class:`Metric` (``from_points``),
  :func:`closest_poses`, :func:`load_task`, :func:`synthesize`.
"""

from .closest import ClosestPoses, closest_poses
from .errors import InputError
from .fourbar import FourBar, Grashof, grashof
from .metric import Metric
from .task import Task, load_fourbar, load_task

__version__ = "0.1.0"


def synthesize(task, **kwargs):  # type: ignore[no-untyped-def]
    """Multi-start synthesis of a four-bar for a task: see :func:`pipeline.synthesis.synthesize`."""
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
