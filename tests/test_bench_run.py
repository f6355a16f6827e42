"""``fourbar bench run``: one whole default run as the benchmark times it, split by its report's stages,
and the iteration timing of the penalized and the bare evolution."""

from __future__ import annotations

import math
import os

from pipeline.bench.run import STAGES, _run_once, iteration_times


def test_a_whole_run_is_timed_from_outside_and_split_by_its_report():
    wall, timings = _run_once(dict(os.environ))
    assert set(STAGES) <= set(timings) and "figures" in timings
    # the process's wall time holds the run's total, and the total the main process's stages, which
    # follow one another (the figures are drawn beside them: their own seconds are not in the sum)
    assert wall >= timings["total"] >= sum(timings[s] for s in STAGES) * 0.99
    assert timings["figures"] > 0 and timings["figures_wait"] >= 0
    # the CPU time of every process of the run: more than the main process's own stages (the workers
    # evolve the starts, the figures' process draws), and at most every core for the whole wall time
    assert timings["synthesis"] < timings["cpu"] <= wall * (os.cpu_count() or 1) * 1.05


def test_iteration_times_are_measured_for_both_settings():
    pen, off = iteration_times(1)
    assert math.isfinite(pen) and math.isfinite(off) and pen > 0 and off > 0


def test_the_built_copy_is_the_package_without_caches_compiled_by_the_build_step(tmp_path, monkeypatch):
    from pipeline import build_backend
    from pipeline.bench import run

    seen: list[str] = []
    monkeypatch.setattr(build_backend, "compile_kernels", lambda root: seen.append(root) or True)
    root, seconds, ok = run._built_copy(str(tmp_path))
    assert ok and seen == [str(tmp_path)] and root == str(tmp_path) and seconds >= 0
    assert (tmp_path / "pipeline" / "compiled.py").is_file()
    assert (tmp_path / "mjcf_templates" / "fourbar.xml").is_file()
    assert not list(tmp_path.rglob("__pycache__")), "the copy starts without any compiled cache"
