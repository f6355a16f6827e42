"""The motion of a four-bar as an animated GIF (drawn by matplotlib, written by Pillow, which ships with
matplotlib).

The frames come from a sequence of coupler poses: the simulated trajectory of a run (MuJoCo's
``coupler_pose``), or an analytic motion. Each frame draws the ground pivots, the crank, the coupler
(the triangle of its two moving pivots and the coupler-frame origin), the follower, the path traced so
far by the coupler origin, and the target poses as short arrows.

Cheap frames: the static part (axes, title, the whole path in grey, the targets) is drawn once; each
frame restores it and draws only the moving artists on it, the ground pivots last (blitting; the same
pixels as a whole redraw). Every frame is mapped to one palette, made once from the last frame
(Pillow's adaptive palette; that frame has every colour), instead of a palette of its own per frame:
the GIF's colours are the few of the drawing, and quantising each frame was most of the time of
writing the file.

matplotlib and Pillow are imported on the first GIF (:func:`pipeline.plots.pyplot`), so that
:func:`frame_indices` costs no import of them.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .fourbar import FourBar
from .plots import literal, pyplot
from .se2 import apply

#: Frames in a GIF (a longer trajectory is subsampled evenly).
DEFAULT_FRAMES = 48
#: Frames per second of the GIF.
DEFAULT_FPS = 16
#: Figure size (inches) and resolution of the frames.
FIGSIZE = (4.0, 4.0)
DPI = 72
#: Colours of the GIF's one palette.
GIF_COLORS = 256
#: Margin around the drawing, as a fraction of its extent.
MARGIN = 0.08
#: Length of a target's direction arrow, as a fraction of the drawing's extent.
ARROW_FRACTION = 0.06


def frame_indices(n_steps: int, frames: int = DEFAULT_FRAMES) -> np.ndarray:
    """``min(frames, n_steps)`` evenly spaced step indices from 0 to ``n_steps − 1`` (int array)."""
    if n_steps <= 0:
        return np.zeros(0, dtype=int)
    k = max(1, min(frames, n_steps))
    return np.unique(np.round(np.linspace(0, n_steps - 1, k)).astype(int))


def write_gif(path: str | os.PathLike[str], fourbar: FourBar, coupler_poses: ArrayLike,
              targets: ArrayLike | None = None, *, frames: int = DEFAULT_FRAMES, fps: int = DEFAULT_FPS,
              title: str = "", blit: bool = True) -> int:
    """Write the GIF of ``fourbar`` moving through ``coupler_poses (T, 3)``; ``targets (n, 3)``
    are drawn as arrows. Non-finite poses are skipped. Returns the number of frames written (0 if
    there is no finite pose, in which case no file is written). ``blit=False`` draws every frame
    whole (slower, the same pixels: a check of the blitting)."""
    from PIL import Image

    poses = np.asarray(coupler_poses, dtype=float).reshape(-1, 3)
    poses = poses[np.all(np.isfinite(poses), axis=1)]
    idx = frame_indices(len(poses), frames)
    if len(idx) == 0:
        return 0
    A0, B0 = fourbar.ground
    pins_a = apply(poses, fourbar.coupler[0])  # (T, 2)
    pins_b = apply(poses, fourbar.coupler[1])
    origin = poses[:, :2]
    tq = np.zeros((0, 3)) if targets is None else np.asarray(targets, dtype=float).reshape(-1, 3)

    pts = np.concatenate([pins_a, pins_b, origin, fourbar.ground, tq[:, :2]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float(max(hi - lo)) or 1.0
    centre = 0.5 * (lo + hi)
    half = 0.5 * extent * (1 + 2 * MARGIN)

    plt = pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    try:
        ax.set_aspect("equal")
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_xticks([])
        ax.set_yticks([])
        if title:
            ax.set_title(literal(title), fontsize=9)
        ax.plot(origin[:, 0], origin[:, 1], color="0.8", lw=0.8, zorder=1)
        if len(tq):
            d = ARROW_FRACTION * extent
            ax.quiver(tq[:, 0], tq[:, 1], d * np.cos(tq[:, 2]), d * np.sin(tq[:, 2]), color="tab:red",
                      angles="xy", scale_units="xy", scale=1, width=0.006, zorder=2)
        pivots, = ax.plot(*fourbar.ground.T, linestyle="none", marker="^", color="k", ms=8, zorder=5,
                          animated=True)  # over the moving links: drawn with them
        trace, = ax.plot([], [], color="tab:blue", lw=1.2, zorder=2, animated=True)
        crank, = ax.plot([], [], color="tab:orange", lw=2.5, zorder=4, animated=True)
        follower, = ax.plot([], [], color="tab:green", lw=2.5, zorder=4, animated=True)
        coupler = ax.fill([0, 0, 0], [0, 0, 0], facecolor="tab:blue", alpha=0.35, edgecolor="tab:blue",
                          zorder=3, animated=True)[0]
        moving = sorted([trace, crank, follower, coupler, pivots], key=lambda a: a.get_zorder())
        canvas: Any = fig.canvas  # Agg: copy_from_bbox, restore_region, buffer_rgba
        canvas.draw()  # the static part, once
        background = canvas.copy_from_bbox(fig.bbox)
        images: list[Image.Image] = []
        palette: Image.Image | None = None
        for k in [idx[-1], *idx]:  # the last frame first, for the palette: it has every colour
            a, b, o = pins_a[k], pins_b[k], origin[k]
            trace.set_data(origin[: k + 1, 0], origin[: k + 1, 1])
            crank.set_data([A0[0], a[0]], [A0[1], a[1]])
            follower.set_data([B0[0], b[0]], [B0[1], b[1]])
            coupler.set_xy(np.array([a, b, o]))
            if blit:
                canvas.restore_region(background)
                for artist in moving:
                    ax.draw_artist(artist)
            else:
                for artist in moving:
                    artist.set_animated(False)
                canvas.draw()
            rgb = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(), "raw", "RGBA",
                                   0, 1).convert("RGB")
            if palette is None:
                palette = rgb.quantize(colors=GIF_COLORS)
                continue
            images.append(rgb.quantize(palette=palette, dither=Image.Dither.NONE))
        images[0].save(os.fspath(path), save_all=True, append_images=images[1:], duration=int(1000 / fps),
                       loop=0)
    finally:
        plt.close(fig)
    return len(idx)
