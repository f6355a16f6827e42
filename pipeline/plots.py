"""Figures of a synthesis (matplotlib, Agg): the look of the seed paper's Figure 1 and Figure 3 (right).

Every function takes the output path first, then the data, writes a PNG and returns the path:

* :func:`plot_poses` — targets (dark) and closest poses (white) as end-effector outlines, the four-bar
  drawn in the configuration that reaches one target (Figure 1);
* :func:`plot_snapshots` — the same for several stages of an evolution side by side (Figure 1's row);
* :func:`plot_coupler_curve` — the path of the coupler origin on every circuit, with targets and
  closest poses;
* :func:`plot_residual` — the metric RMS against iteration (log scale);
* :func:`plot_residuals` — several residual curves on one axis (Figure 3, right: dotted and solid).

The end-effector outline is the polygon of the task's feature points, or, when the task has none (the
default square is an implementation detail), a triangle pointing along the coupler's x axis with the
size of the default square.

matplotlib (about a third of a second to import) is imported on the first drawing, by
:func:`pyplot`: a module that needs only this one's constants or :func:`outline` (the HTML page, a run
that draws its figures in a process of its own) does not load it.
"""

from __future__ import annotations

import io
import os
import warnings
from collections.abc import Sequence
from functools import cache
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from .closest import ClosestPoses
from .fourbar import FourBar, configuration, loops
from .se2 import Array, apply
from .task import Task

if TYPE_CHECKING:
    from matplotlib.axes import Axes

#: Figure resolution and size (inches) of single-panel figures.
DPI = 120
FIGSIZE = (6.4, 5.2)
#: zlib level of the PNG files: 1 writes them several times faster than the default 6, about a third
#: larger (a figure of flat colours compresses well either way).
PNG_COMPRESSION = 1
#: Samples per circuit of the drawn coupler curves.
CURVE_SAMPLES = 400
#: Smallest residual drawn on the log axis (an exact fit reaches rounding).
RESIDUAL_FLOOR = 1e-16

TARGET_STYLE = {"facecolor": "0.25", "edgecolor": "k", "alpha": 0.85, "lw": 0.8}
CLOSEST_STYLE = {"facecolor": "none", "edgecolor": "tab:red", "alpha": 1.0, "lw": 1.1}


@cache
def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display), imported on the first call. A character
    that its fonts lack (a task named in Chinese, an emoji) is drawn as a box without a warning on
    stderr for each figure: a run with ``--quiet`` prints nothing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    warnings.filterwarnings("ignore", message=r"Glyph \d+ .*missing from", category=UserWarning)
    return plt


def literal(text: str) -> str:
    """``text`` as matplotlib draws it literally: its dollar signs escaped, so that a task's name or
    units with ``$`` in them are not parsed as mathtext (an unbalanced formula raised, and a
    balanced one was typeset)."""
    return text.replace("$", r"\$")


def warm_up() -> None:
    """Import matplotlib and draw a small figure into memory (fonts, text layout and the PNG writer
    loaded), so that a process's first real figure costs what the later ones do (a process that draws
    a run's figures calls it before their inputs exist)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE)
    ax.semilogy([0.0, 1.0, 2.0], [1.0, 0.1, 0.01], "-", label="warm-up")
    ax.set_xlabel("iteration")
    ax.set_title("warm-up", fontsize=9)
    ax.legend(fontsize=7)
    _write(fig, io.BytesIO())


def outline(task: Task) -> Array:
    """The end-effector outline in the coupler frame, ``(k, 2)`` (module doc)."""
    pts = np.asarray(task.metric.points, dtype=float)
    if not task.feature_points_default and len(pts) >= 3:
        c = pts.mean(axis=0)
        return pts[np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]))]  # a simple polygon
    half = float(np.max(np.abs(pts))) if len(pts) else 0.1 * task.scale
    return half * np.array([[-1.0, -0.6], [1.2, 0.0], [-1.0, 0.6]])


def _labels(ax: Axes, task: Task) -> None:
    unit = f" ({literal(task.units)})" if task.units else ""
    ax.set_xlabel(f"x{unit}")
    ax.set_ylabel(f"y{unit}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3, alpha=0.5)


def _shapes(ax: Axes, poses: Array, shape: Array, style: dict[str, Any], label: str) -> None:
    from matplotlib.patches import Polygon

    for k, p in enumerate(np.asarray(poses, dtype=float).reshape(-1, 3)):
        if not np.all(np.isfinite(p)):
            continue
        ax.add_patch(Polygon(apply(p, shape), closed=True, label=label if k == 0 else None, **style))
        ax.plot(p[0], p[1], ".", color=style["edgecolor"], ms=2)


def draw_fourbar(ax: Axes, fb: FourBar, pose: Array, *, color: str = "tab:blue") -> None:
    """The four-bar in the configuration with coupler pose ``pose (3,)``: ground pivots, crank,
    coupler triangle (both moving pivots and the coupler origin) and follower."""
    from matplotlib.patches import Polygon

    A0, B0 = fb.ground
    A, B = apply(pose, fb.coupler[0]), apply(pose, fb.coupler[1])
    origin = np.asarray(pose[:2], dtype=float)
    ax.plot([A0[0], B0[0]], [A0[1], B0[1]], "k--", lw=0.8, label="ground")
    ax.plot([A0[0], A[0]], [A0[1], A[1]], "-", color=color, lw=2.2, label="crank")
    ax.plot([B0[0], B[0]], [B0[1], B[1]], "-", color="tab:green", lw=2.2, label="follower")
    tri = np.array([A, B, origin])
    ax.add_patch(Polygon(tri, closed=True, facecolor=color, alpha=0.15, edgecolor=color, lw=1.5,
                         label="coupler"))
    ax.plot(*np.array([A0, B0]).T, "k^", ms=9)
    _driven_pivot(ax, fb)
    ax.plot(*np.array([A, B]).T, "o", color="k", mfc="white", ms=6)


def _driven_pivot(ax: Axes, fb: FourBar) -> None:
    """Ring and label the driven ground pivot (A0: the crank's, SPEC §1)."""
    A0 = fb.ground[0]
    ax.plot(A0[0], A0[1], "o", ms=15, mfc="none", mec="tab:red", mew=1.6, label="driven pivot (A0)")
    ax.annotate("A0 driven", xy=(float(A0[0]), float(A0[1])), fontsize=7, color="tab:red",
                xytext=(6, -10), textcoords="offset points")


def _panel(ax: Axes, fb: FourBar, task: Task, closest: ClosestPoses, at: int, title: str) -> None:
    shape = outline(task)
    _shapes(ax, task.poses, shape, TARGET_STYLE, "target poses")
    if closest.assembled:
        _shapes(ax, closest.pose, shape, CLOSEST_STYLE, "closest poses")
        i = int(np.clip(at, 0, len(task.poses) - 1))
        draw_fourbar(ax, fb, closest.pose[i])
        ax.annotate(f"at target {i}", xy=(float(closest.pose[i, 0]), float(closest.pose[i, 1])),
                    fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.autoscale_view()
    _labels(ax, task)
    ax.set_title(literal(title), fontsize=9)


def plot_poses(path: str | os.PathLike[str], fourbar: FourBar, task: Task, closest: ClosestPoses, *,
               at: int | None = None, title: str | None = None) -> str:
    """Targets and closest poses as outlines and the four-bar reaching target ``at`` (0-based;
    default the third, as in the seed paper's Figure 1). Returns ``path``."""
    fig, ax = pyplot().subplots(figsize=FIGSIZE)
    _panel(ax, fourbar, task, closest, 2 if at is None else at,
           title or f"{task.name}: targets and closest poses")
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def plot_snapshots(path: str | os.PathLike[str], task: Task,
                   stages: Sequence[tuple[str, FourBar, ClosestPoses]], *, at: int = 2) -> str:
    """Several stages of an evolution side by side (the seed paper's Figure 1: initial four-bar,
    after 15 and after 30 iterations): ``stages`` are ``(title, four-bar, closest poses)``."""
    fig, axes = pyplot().subplots(1, len(stages), figsize=(4.6 * len(stages), 4.4), squeeze=False)
    for ax, (title, fb, cl) in zip(axes[0], stages, strict=True):
        _panel(ax, fb, task, cl, at, title)
    axes[0][0].legend(fontsize=6, loc="best")
    return _save(fig, path)


def plot_coupler_curve(path: str | os.PathLike[str], fourbar: FourBar, task: Task,
                       closest: ClosestPoses | None = None, *, title: str | None = None) -> str:
    """The path of the coupler origin on every circuit (sampled), the target positions and, if
    given, the closest poses' positions. Returns ``path``."""
    fig, ax = pyplot().subplots(figsize=FIGSIZE)
    colors = ("tab:blue", "tab:orange")
    for k, xy in enumerate(coupler_curves(fourbar)):
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colors[k % 2], lw=1.2, label=f"circuit {k}")
    ax.plot(task.poses[:, 0], task.poses[:, 1], "ks", ms=5, label="targets")
    for i, p in enumerate(task.poses):
        ax.annotate(str(i), xy=p[:2], fontsize=7, xytext=(3, 3), textcoords="offset points")
    if closest is not None and closest.assembled:
        ax.plot(closest.pose[:, 0], closest.pose[:, 1], "o", mfc="none", color="tab:red", ms=7,
                label="closest poses")
    ax.plot(*fourbar.ground.T, "k^", ms=9, label="ground pivots")
    _driven_pivot(ax, fourbar)
    _labels(ax, task)
    ax.set_title(literal(title or f"{task.name}: coupler curve (path of the coupler origin)"), fontsize=9)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def coupler_curves(fb: FourBar, samples: int = CURVE_SAMPLES) -> list[Array]:
    """The path of the coupler origin on every circuit, ``(samples + 1, 2)`` each (NaN where the
    sampled configuration does not assemble): what :func:`plot_coupler_curve` draws (and the page)."""
    out = []
    for lp in loops(fb):
        phi, sig = lp.crank(np.arange(samples + 1) / samples)
        cfg = configuration(fb, phi, sig)
        out.append(np.where(cfg.valid[:, None], cfg.pose[:, :2], np.nan))
    return out


def residual_curve(data: Any) -> Array:
    """The metric RMS per iterate from an evolution or synthesis result (its ``residuals``), a
    sequence of iteration records (their ``residual``), or plain numbers."""
    if hasattr(data, "residuals"):
        return np.asarray(data.residuals, dtype=float)
    if hasattr(data, "history"):
        data = data.history
    vals = [r.residual if hasattr(r, "residual") else r for r in data]
    return np.asarray(vals, dtype=float)


def plot_residuals(path: str | os.PathLike[str], curves: Sequence[tuple[str, Any]], *,
                   styles: Sequence[str] = ("-", ":", "--", "-."), title: str | None = None,
                   ylabel: str = "metric RMS √(Σ dist²/n)") -> str:
    """Several residual curves on one log axis (``curves``: ``(label, data)``, data as in
    :func:`residual_curve`): the seed paper's Figure 3 (right) uses a solid and a dotted one."""
    fig, ax = pyplot().subplots(figsize=(6.4, 4.2))
    for k, (label, data) in enumerate(curves):
        r = residual_curve(data)
        ax.semilogy(np.arange(len(r)), np.maximum(r, RESIDUAL_FLOOR), styles[k % len(styles)], color="k",
                    lw=1.4, label=label)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    if title:
        ax.set_title(literal(title), fontsize=9)
    if any(label for label, _ in curves):
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_residual(path: str | os.PathLike[str], data: Any, *, title: str | None = None) -> str:
    """The metric RMS against iteration, log scale (``data`` as in :func:`residual_curve`)."""
    return plot_residuals(path, [("", data)], title=title or "residual during the evolution")


def plot_torque(path: str | os.PathLike[str], dyn: Any, *, title: str | None = None) -> str:
    """Crank torque (N·m, the virtual-work torque dashed) and power (W) of a
    :class:`pipeline.dynamics.DynamicsResult` in two panels over the crank angle (degrees, continuous
    from the start of the sweep). At constant speed the power is the torque times the speed, so the
    two curves have one shape; the panels give each its own unit."""
    deg = np.degrees(np.asarray(dyn.crank_angle, dtype=float))
    fig, (ax, ax2) = pyplot().subplots(2, 1, figsize=FIGSIZE, sharex=True)
    ax.plot(deg, dyn.torque, color="tab:blue", lw=1.6, label="MuJoCo")
    ax.plot(deg, dyn.virtual_work, color="k", lw=0.8, ls="--", label="virtual work")
    ax.set_ylabel("crank torque (N·m)")
    ax.legend(loc="best", fontsize=8)
    ax2.plot(deg, dyn.power, color="tab:red", lw=1.2)
    ax2.set_ylabel("power (W)")
    ax2.set_xlabel("crank angle (deg, world angle of A0→A)")
    for a in (ax, ax2):
        a.axhline(0.0, color="0.7", lw=0.6)
        a.grid(alpha=0.3)
    ax.set_title(literal(title or "crank torque and power at constant speed"))
    return _save(fig, path)


def _save(fig: Any, path: str | os.PathLike[str]) -> str:
    _write(fig, path)
    return os.fspath(path)


def _write(fig: Any, target: str | os.PathLike[str] | IO[bytes]) -> None:
    """Lay ``fig`` out tightly, write it as a PNG to ``target`` (a path or a binary file) and close it.
    ``tight_layout`` leaves a placeholder layout engine on the figure, and with any engine set,
    ``savefig`` draws the whole figure once more before the real drawing (to lay it out): the engine
    is removed first, which saves a sixth of a figure's time and writes the same bytes."""
    fig.tight_layout()
    fig.set_layout_engine(None)
    fig.savefig(target, dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESSION})
    pyplot().close(fig)
