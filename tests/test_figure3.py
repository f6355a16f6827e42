"""The seed paper's Figure 3 experiment and the trade-off at 30° (pipeline.experiments)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.circuits import analyse, defects
from pipeline.closest import closest_poses
from pipeline.experiments import (
    FIGURE3_LINKAGE,
    FIGURE3_SAMPLES,
    figure3,
    figure3_start,
    figure3_task,
    figure3_task_json,
    plot_figure3,
    plot_tradeoff,
    transmission_tradeoff,
)
from pipeline.fourbar import Grashof, grashof
from pipeline.task import builtin_task_path, load_task


def test_builtin_task_is_the_documented_construction():
    task = figure3_task()
    doc = figure3_task_json()
    assert np.allclose(task.poses, np.array(doc["poses"]), atol=1e-12)
    pub = task.published_solution
    assert np.allclose(pub.params, FIGURE3_LINKAGE.params)
    assert grashof(pub) == Grashof.CRANK_ROCKER
    # the generating linkage is exact, with the targets on the circuits they were sampled on
    a = analyse(pub, task)
    assert np.max(a.closest.distance) < 1e-9
    assert a.closest.circuit.tolist() == [k for k, _ in FIGURE3_SAMPLES]
    assert a.defects.circuit_defect
    # the start is defect-free: non-Grashof, one circuit
    start = figure3_start()
    assert grashof(start) == Grashof.NON_GRASHOF
    cl = closest_poses(start, task.poses, task.metric)
    assert not defects(start, cl, False).circuit_defect


def test_figure3_both_outcomes(tmp_path):
    r = figure3(starts=12)
    dscale = math.sqrt(r.task.metric.mass) * r.task.scale
    # the multi-start finds exact solutions, and every one has a circuit defect
    assert r.exact and all(a.defects.circuit_defect for a in r.exact)
    # without penalties: the defective exact solution (residual → 0)
    assert r.plain.residual < 1e-9 * dscale
    assert r.plain_analysis.defects.circuit_defect
    assert np.allclose(r.plain.fourbar.params, FIGURE3_LINKAGE.params, atol=1e-6)
    # with the folding penalty: defect-free, small but non-zero residual
    assert not r.penalized_analysis.defects.circuit_defect
    assert 1e-4 * dscale < r.penalized.residual < 0.05 * dscale
    assert any(h.penalties for h in r.penalized.history)
    path = plot_figure3(r, tmp_path / "figure3.png")
    assert (tmp_path / "figure3.png").stat().st_size > 10_000 and path.endswith("figure3.png")
    j = r.to_json()
    assert j["without_penalty"]["defects"]["circuit"] and not j["with_folding_penalty"]["defects"]["circuit"]


def test_hsieh_with_penalties_at_30_degrees_is_defect_free_and_drivable(tmp_path):
    task = load_task(builtin_task_path("hsieh2017-9"))
    tr = transmission_tradeoff(task, minima=(30.0,), starts=8, seed=1, continuation=False)
    (p,) = tr.points
    assert p.feasible >= 1 and p.fourbar is not None
    assert p.defects == {"circuit": False, "branch": False, "order": False}
    assert 30.0 - 1e-6 <= p.transmission_min_deg and p.transmission_max_deg <= 150.0 + 1e-6
    # the thesis' linkage is more accurate but puts targets at the crank's dead point
    assert tr.reference["defects"]["branch"] and tr.reference["transmission_max_deg"] > 170.0
    assert p.position_rms > tr.reference["position_rms"]
    plot_tradeoff(tr, tmp_path / "tradeoff.png")
    assert (tmp_path / "tradeoff.png").stat().st_size > 10_000
    assert "thesis" in tr.table()
