"""Imported by a run of a test in ``tests/test_run.py`` and preloaded by its fork server: in every process
forked from either (the workers and the figures' process) the coupler-curve figure fails."""

import pipeline.plots


def _broken(*args: object, **kwargs: object) -> None:
    raise RuntimeError("the coupler curve broke")


pipeline.plots.plot_coupler_curve = _broken  # type: ignore[assignment]
