"""Figures: every plotting function writes a readable PNG at the path it returns."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from pipeline import load_task
from pipeline.closest import closest_poses
from pipeline.evolution import evolve
from pipeline.penalties import PenaltySettings
from pipeline.plots import (
    outline,
    plot_coupler_curve,
    plot_poses,
    plot_residual,
    plot_residuals,
    plot_snapshots,
    residual_curve,
)
from pipeline.task import builtin_task_path, task_from_json


@pytest.fixture(scope="module")
def run():
    task = load_task(builtin_task_path("hsieh2017-9"))
    fb = task.published_solution
    res = evolve(fb, task.poses, task.metric, scale=task.scale, penalties=PenaltySettings.off())
    return task, fb, res


def _png(path) -> np.ndarray:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert np.ptp(img[..., :3]) > 0  # not a blank canvas
    return img


def test_each_figure_is_written_where_it_says(tmp_path, run) -> None:
    task, fb, res = run
    cl0 = closest_poses(fb, task.poses, task.metric)
    paths = [
        plot_poses(tmp_path / "poses.png", res.fourbar, task, res.closest),
        plot_coupler_curve(tmp_path / "curve.png", res.fourbar, task, res.closest),
        plot_residual(tmp_path / "res.png", res.history),
        plot_residuals(tmp_path / "two.png", [("plain", res), ("start only", [cl0.distance.mean()] * 3)]),
        plot_snapshots(tmp_path / "snap.png", task,
                       [("initial", fb, cl0), ("final", res.fourbar, res.closest)]),
    ]
    for p in paths:
        assert isinstance(p, str) and p.endswith(".png")
        _png(p)
    wide = mpimg.imread(paths[-1])
    assert wide.shape[1] > wide.shape[0]  # the snapshot row is side by side


def test_residual_curve_reads_results_records_and_numbers(run) -> None:
    _, _, res = run
    assert np.array_equal(residual_curve(res), res.residuals)
    assert np.array_equal(residual_curve(res.history), [r.residual for r in res.history])
    assert np.array_equal(residual_curve([1.0, 0.5]), [1.0, 0.5])
    assert residual_curve(res)[-1] == res.residual


def test_outline_is_the_feature_polygon_or_a_triangle() -> None:
    poses = [[0, 0, 0], [1, 0, 0.5], [2, 1, 1.0]]
    default = task_from_json({"poses": poses})
    tri = outline(default)
    assert tri.shape == (3, 2)
    pts = [[0, 0], [1, 0], [1, 1], [0, 1]]
    given = task_from_json({"poses": poses, "feature_points": [pts[0], pts[2], pts[1], pts[3]]})
    poly = outline(given)
    assert poly.shape == (4, 2) and {tuple(p) for p in poly} == {tuple(map(float, p)) for p in pts}
    # ordered around the centre: consecutive edges never cross the centre (a simple polygon)
    ang = np.arctan2(poly[:, 1] - 0.5, poly[:, 0] - 0.5)
    assert np.all(np.diff(ang) > 0)


def test_a_four_bar_that_does_not_assemble_still_draws(tmp_path, run) -> None:
    task, _, _ = run
    from pipeline.fourbar import FourBar

    far = FourBar(np.array([[0.0, 0.0], [1000.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, 1.0)
    cl = closest_poses(far, task.poses, task.metric)
    _png(plot_poses(tmp_path / "p.png", far, task, cl))
    _png(plot_coupler_curve(tmp_path / "c.png", far, task, cl))


def test_matplotlib_loads_with_the_first_drawing_not_with_the_modules() -> None:
    """The command line and the modules that need only the figures' constants (the page, the batch,
    the runner) do not import matplotlib (a third of a second); the first figure does."""
    import subprocess
    import sys

    code = ("import sys\n"
            "from pipeline.cli import build_parser\n"
            "build_parser()\n"
            "import pipeline.animation, pipeline.batch, pipeline.burmester_plot, pipeline.html\n"
            "import pipeline.plots, pipeline.runner\n"
            "heavy = sorted(m for m in ('matplotlib', 'PIL', 'playwright') if m in sys.modules)\n"
            "assert not heavy, heavy\n"
            "pipeline.plots.pyplot()\n"
            "import matplotlib\n"
            "assert 'matplotlib.pyplot' in sys.modules and matplotlib.get_backend().lower() == 'agg'\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_a_figure_is_drawn_once_when_saved_and_as_the_layout_engine_would_draw_it(tmp_path, run,
                                                                                   monkeypatch) -> None:
    """``tight_layout`` leaves a placeholder engine that makes ``savefig`` draw the figure twice; the
    figures are saved with one drawing and the same pixels as with the engine left in place."""
    from matplotlib.figure import Figure

    task, _, res = run
    plot_poses(tmp_path / "lean.png", res.fourbar, task, res.closest)
    draws = []
    real_draw = Figure.draw
    monkeypatch.setattr(Figure, "draw", lambda self, renderer: (draws.append(1), real_draw(self, renderer)))
    plot_poses(tmp_path / "counted.png", res.fourbar, task, res.closest)
    assert len(draws) == 1
    real_set = Figure.set_layout_engine

    def keep_engine(self, layout=None, **kwargs):  # the placeholder engine stays
        return None if layout is None else real_set(self, layout, **kwargs)

    monkeypatch.setattr(Figure, "set_layout_engine", keep_engine)
    draws.clear()
    plot_poses(tmp_path / "engine.png", res.fourbar, task, res.closest)
    assert len(draws) == 2  # the check above can fail
    assert np.array_equal(mpimg.imread(tmp_path / "lean.png"), mpimg.imread(tmp_path / "engine.png"))


def test_a_name_in_characters_the_fonts_lack_draws_without_a_warning(tmp_path) -> None:
    """A task named in Chinese (validation accepts it) drew each figure with matplotlib's "Glyph …
    missing from font" warnings on stderr, through ``--quiet``."""
    import subprocess
    import sys

    code = (
        "from pipeline.plots import plot_residual\n"
        f"plot_residual({str(tmp_path / 'r.png')!r}, [3.0, 1.0, 0.5], title='四杆机构 🔧')\n"
    )
    p = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", code], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    _png(tmp_path / "r.png")


@pytest.mark.parametrize("text", ["$x^$ \\frac{", "$\\notacommand{$", "costs $5 or $6", "$x^2$"])
def test_dollar_signs_in_a_name_or_units_are_drawn_as_they_are(tmp_path, run, text) -> None:
    """A task's name and units reach the titles and axis labels: with ``$`` in them matplotlib parsed
    mathtext, and an unbalanced formula raised from the layout (a traceback from ``fourbar run``);
    now every figure draws (the dollar signs escaped, :func:`pipeline.plots.literal`)."""
    from pipeline.animation import write_gif
    from pipeline.burmester import exact_fourbars
    from pipeline.burmester_plot import plot_burmester

    task, fb, res = run
    odd = task_from_json({**task.to_json(), "name": text, "units": text})
    cl = closest_poses(fb, odd.poses, odd.metric)
    _png(plot_poses(str(tmp_path / "p.png"), fb, odd, cl))
    _png(plot_coupler_curve(str(tmp_path / "c.png"), fb, odd, cl))
    _png(plot_residual(str(tmp_path / "r.png"), residual_curve(res), title=f"{text}: residual"))
    assert write_gif(str(tmp_path / "m.gif"), fb, cl.pose, odd.poses, title=text) > 0
    five = task_from_json({**odd.to_json(), "poses": odd.poses[:5].tolist()})
    _png(plot_burmester(str(tmp_path / "b.png"), five, exact_fourbars(five)))
