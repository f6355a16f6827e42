"""The GIF of a motion: blitted frames (the static part drawn once) are the frames drawn whole."""

from __future__ import annotations

import numpy as np
from fourbars import random_fourbar
from PIL import Image

from pipeline.animation import write_gif
from pipeline.fourbar import Grashof, configuration, loops


def _frames(path) -> list[np.ndarray]:
    with Image.open(path) as im:
        out = []
        for k in range(im.n_frames):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB"), dtype=int))
    return out


def test_blitted_frames_are_the_frames_drawn_whole(tmp_path):
    fb = random_fourbar(np.random.default_rng(5), Grashof.CRANK_ROCKER)
    phi, sig = loops(fb)[0].crank(np.linspace(0, 1, 90, endpoint=False))
    poses = configuration(fb, phi, sig).pose
    targets = poses[::15] + 0.05
    n = write_gif(tmp_path / "blit.gif", fb, poses, targets, frames=12, title="t")
    m = write_gif(tmp_path / "whole.gif", fb, poses, targets, frames=12, title="t", blit=False)
    fast, slow = _frames(tmp_path / "blit.gif"), _frames(tmp_path / "whole.gif")
    assert n == m == len(fast) == len(slow) == 12
    for a, b in zip(fast, slow, strict=True):
        assert np.array_equal(a, b)
    # and the motion moves: consecutive frames differ, and each shows the orange crank
    assert all(not np.array_equal(a, b) for a, b in zip(fast, fast[1:], strict=False))
    orange = np.array([255, 127, 14])
    assert all(np.sum(np.all(np.abs(f - orange) < 30, axis=-1)) > 20 for f in fast)
