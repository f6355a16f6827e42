"""The classic Burmester picture of a five-pose exact synthesis (matplotlib, Agg, as :mod:`pipeline.plots`).

Left, the coupler frame: the circle-point curves of poses {0, 1, 2, 3} and {0, 1, 2, 4} of the five
(sampled by :func:`pipeline.burmester.curves`) and the Burmester points, where they meet. Right, the
world: the two centre-point curves, the centre points, and the five poses' positions.
"""

from __future__ import annotations

import os

import numpy as np

from . import se2
from .burmester import ExactSynthesis, curves
from .plots import DPI, _save, literal, pyplot
from .task import Task

#: The curves are sampled over a window about the Burmester points (centre points) whose half-width
#: is this many times their largest distance from their mean, and at least ``MIN_WINDOW`` spreads of
#: the pose positions.
WINDOW_MARGIN = 1.6
MIN_WINDOW = 0.6
#: Sample lines per direction.
LINES = 500


def plot_burmester(path: str | os.PathLike[str], task: Task, exact: ExactSynthesis) -> str:
    """Write the Burmester figure of ``exact`` (for ``task``) to ``path`` (PNG); returns ``path``."""
    res = exact.burmester
    q = res.poses
    L = res.scale
    fig, (ax_m, ax_c) = pyplot().subplots(1, 2, figsize=(11.0, 5.2))
    circle = np.array([d.circle_point for d in res.dyads]).reshape(-1, 2)
    centre = np.array([d.centre_point for d in res.dyads]).reshape(-1, 2)
    inverse_q = se2.inverse(q)  # the centre points are the circle points of the inverse motion
    used = [int(i) for i in exact.indices]  # (the task's own indices of the five poses, from 0)
    styles = (("tab:blue", f"poses {used[0]}, {used[1]}, {used[2]}, {used[3]}"),
              ("tab:orange", f"poses {used[0]}, {used[1]}, {used[2]}, {used[4]}"))
    for ax, poses, pts, what in ((ax_m, q, circle, "circle"), (ax_c, inverse_q, centre, "centre")):
        mid = pts.mean(axis=0) if len(pts) else (np.zeros(2) if what == "circle" else q[:, :2].mean(axis=0))
        seen = pts if what == "circle" else np.concatenate([pts, q[:, :2]])
        reach = float(np.max(np.abs(seen - mid))) if len(seen) else 0.0
        half = max(MIN_WINDOW * L, (WINDOW_MARGIN if what == "circle" else 1.1) * reach)
        for subset, (color, label) in zip(([0, 1, 2, 3], [0, 1, 2, 4]), styles, strict=True):
            cv = curves(poses[subset], lines=LINES, half_width=half, centre=mid)
            ax.plot(*cv.circle_points.T, ".", ms=0.8, color=color)
            ax.plot([], [], "-", color=color, label=f"{what}-point curve, {label}")
        for k, p in enumerate(pts):
            ax.plot(*p, "o" if what == "circle" else "^", ms=8, mfc="white" if what == "circle" else "k",
                    mec="k")
            ax.annotate(f"{'m' if what == 'circle' else 'c'}{k}", xy=tuple(p), fontsize=8, xytext=(5, 5),
                        textcoords="offset points")
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
    for s in res.sliders:
        ax_m.plot(*s.circle_point, "s", ms=8, mfc="white", mec="tab:red", label="slider circle point")
    ax_c.plot(q[:, 0], q[:, 1], "ks", ms=4, mfc="none", label="pose positions")
    unit = f" ({literal(task.units)})" if task.units else ""
    for ax, title in ((ax_m, f"circle points (coupler frame): {len(res.dyads)} real Burmester points"),
                      (ax_c, "centre points (world)")):
        ax.set_xlabel(f"x{unit}")
        ax.set_ylabel(f"y{unit}")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"{literal(task.name)}: Burmester points of poses {list(exact.indices)}", fontsize=10)
    fig.set_dpi(DPI)
    return _save(fig, path)
