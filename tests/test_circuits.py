"""Circuits, branches, order and defects (SPEC §6), against labels from independent constructions."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from fourbars import TYPES, random_fourbar

from pipeline.circuits import (
    analyse,
    branch_sets,
    cyclically_ordered,
    dead_point_sine,
    defects,
    folding_margins,
    loop_parameter,
    transmission_angles,
)
from pipeline.closest import ClosestPoses, closest_poses
from pipeline.fourbar import FourBar, Grashof, configuration, grashof, loops, transmission_angle
from pipeline.metric import Metric
from pipeline.task import builtin_task_path, load_task

CORPUS = os.path.join(os.path.dirname(__file__), "data", "defect_corpus.json")
ANGLE_TOL = 1e-9


def _corpus() -> list[dict]:
    with open(CORPUS) as fh:
        return json.load(fh)["cases"]


def _closest(case: dict) -> tuple[FourBar, ClosestPoses]:
    fb = FourBar.from_json(case["fourbar"])
    q = np.array(case["poses"])
    return fb, closest_poses(fb, q, Metric.default_for(q))


def test_corpus_covers_every_type_and_scenario():
    cases = _corpus()
    assert len(cases) >= 200
    assert {c["grashof"] for c in cases} == {str(t) for t in TYPES}
    assert {True, False} == {c["perturbed"] for c in cases}
    for key in ("circuit", "branch", "order"):
        assert {c["expected"][key] for c in cases} == {True, False}
    assert any([0, 1] in c["labels"]["branches"] for c in cases)  # exactly at a dead point
    assert any(c["scenario"].startswith("near-dead-point") for c in cases)


def test_detector_agrees_with_the_construction_on_the_whole_corpus():
    wrong = []
    for case in _corpus():
        fb, cp = _closest(case)
        d = defects(fb, cp, case["ordered"])
        got = {"circuit": d.circuit_defect, "branch": d.branch_defect, "order": d.order_defect}
        if (got != case["expected"] or d.circuit.tolist() != case["labels"]["circuit"]
                or [sorted(b) for b in d.branches] != case["labels"]["branches"]):
            wrong.append((case["name"], got, case["expected"]))
    assert not wrong, wrong[:5]


def _joint_sign(fb: FourBar, A: complex, B: complex) -> int:
    """SPEC §6 label: the sign of the angle at a joint not on the shortest link."""
    A0, B0 = complex(*fb.ground[0]), complex(*fb.ground[1])
    lens = fb.lengths
    shortest = min(lens, key=lambda k: lens[k])
    at = {"ground": (A, A0, B), "crank": (B, A, B0), "coupler": (B0, B, A0), "follower": (A0, B0, A)}
    vertex, p, q = at[shortest]
    return int(np.sign(((np.conj(p - vertex)) * (q - vertex)).imag))


def test_circuit_labels_partition_like_the_joint_angle_sign_on_grashof_cases():
    checked = 0
    for case in _corpus():
        if case["grashof"] == str(Grashof.NON_GRASHOF):
            continue
        fb, cp = _closest(case)
        cfg = configuration(fb, cp.crank_angle, np.where(cp.sigma == 0, 1.0, cp.sigma))
        signs = [_joint_sign(fb, a, b) for a, b in zip(cfg.A, cfg.B, strict=True)]
        labels = case["labels"]["circuit"]
        for i in range(len(labels)):
            for j in range(i):
                assert (labels[i] == labels[j]) == (signs[i] == signs[j]), case["name"]
        checked += 1
    assert checked > 100


@pytest.mark.parametrize("kind", TYPES)
def test_loop_parameter_inverts_the_loop_chart(kind):
    rng = np.random.default_rng(3)
    fb = random_fourbar(rng, kind)
    u = np.linspace(0.01, 0.99, 37)
    for lo in loops(fb):
        phi, sig = lo.crank(u)
        assert np.allclose(loop_parameter(lo, phi, sig), u, atol=1e-7)


@pytest.mark.parametrize("kind", TYPES)
def test_transmission_angle_by_law_of_cosines_matches_the_pins(kind):
    rng = np.random.default_rng(4)
    fb = random_fourbar(rng, kind)
    for lo in loops(fb):
        phi, sig = lo.crank(np.linspace(0.02, 0.98, 25))
        cfg = configuration(fb, phi, sig)
        assert np.allclose(transmission_angles(fb, phi, sig), transmission_angle(fb, cfg.A, cfg.B),
                           atol=1e-7)


def test_dead_points_are_in_both_branches_and_have_extreme_transmission():
    rng = np.random.default_rng(5)
    fb = random_fourbar(rng, Grashof.NON_GRASHOF)
    (lo,) = loops(fb)
    phi, sig = lo.crank(np.array([0.0, 0.5, 0.25, 0.75]))
    assert [sorted(b) for b in branch_sets(fb, phi, sig)] == [[0, 1], [0, 1], [0], [1]]
    assert np.all(dead_point_sine(fb, phi[:2], sig[:2]) < 1e-6)
    mu = np.degrees(transmission_angles(fb, phi[:2], sig[:2]))
    assert np.all(np.minimum(mu, 180 - mu) < 1e-3)


@pytest.mark.parametrize(("u", "expected"), [
    ([0.1, 0.2, 0.3], True), ([0.3, 0.2, 0.1], True), ([0.9, 0.1, 0.2], True),
    ([0.1, 0.3, 0.2], True), ([0.1, 0.3, 0.2, 0.4], False),
    ([0.2, 0.9, 0.1, 0.5], False), ([0.5, 0.5, 0.6], True),
    ([0.1, 0.5, 0.9, 0.05], True), ([0.1, 0.5, 0.9, 0.2], False),
])
def test_cyclic_order_against_hand_worked_sequences(u, expected):
    assert cyclically_ordered(u)[0] is expected


def test_folding_margins_vanish_exactly_at_the_three_kinds_of_change_point():
    rng = np.random.default_rng(6)
    for i, (g, r1, h) in enumerate([(3.0, 1.0, 2.5), (2.0, 1.5, 3.0), (3.0, 2.0, 1.5)]):
        r2 = [g + h - r1, r1 + g - h, r1 - g + h][i]  # C1, C2, C3 zero respectively
        A0 = rng.normal(size=2)
        fb = FourBar(np.array([A0, A0 + [g, 0.0]]), np.array([[0.0, 0.0], [h, 0.0]]), r1, r2)
        C = folding_margins(fb)
        assert C[i] < 1e-20 and np.all(np.delete(C, i) > 1e-4)
        assert grashof(fb) == Grashof.CHANGE_POINT
    clean = random_fourbar(np.random.default_rng(7), Grashof.CRANK_ROCKER)
    assert np.all(folding_margins(clean) > 1e-4)


def test_a_four_bar_that_never_assembles_has_every_defect():
    fb = FourBar(np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, 1.0)
    q = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5], [0.0, 1.0, 1.0]])
    cp = closest_poses(fb, q, Metric.default_for(q))
    d = defects(fb, cp, True)
    assert d.circuit_defect and d.branch_defect and d.order_defect


def test_hsieh_thesis_linkage_analysis():
    task = load_task(builtin_task_path("hsieh2017-9"))
    a = analyse(task.published_solution, task)
    out = a.to_json()
    json.dumps(out, allow_nan=False)
    assert set(out) >= {"grashof", "lengths", "closest", "defects", "folding"}
    assert set(out["defects"]) >= {"circuit", "branch", "order"}
    assert set(out["folding"]) == {"C1", "C2", "C3"}
    row_keys = {"pose", "distance", "position_error", "angle_error_deg", "crank_angle_deg", "sigma",
                "circuit", "branch", "transmission_angle_deg"}
    assert len(out["closest"]) == 9 and all(set(r) >= row_keys for r in out["closest"])
    # the thesis' fit: position RMS about 0.11 and two targets near the crank's dead point (μ ≈ 180°)
    assert out["rms"]["position"] == pytest.approx(0.11, abs=0.02)
    mu = np.array([r["transmission_angle_deg"] for r in out["closest"]])
    assert np.sum(mu > 170.0) >= 2
    assert out["grashof"] == str(grashof(task.published_solution))


def test_a_loop_of_a_single_crank_angle_has_parameters_without_a_division_by_zero() -> None:
    """Ground 3, crank, coupler and follower 1: the linkage assembles at one crank angle only,
    folded flat (a rocking loop of half-width 0); its loop parameter divided by that width (numpy's
    divide-by-zero warnings on the stderr of ``fourbar check``)."""
    import warnings

    from pipeline.circuits import loop_parameter
    from pipeline.fourbar import FourBar, loops

    fb = FourBar(ground=[[0.0, 0.0], [3.0, 0.0]], coupler=[[0.0, 0.0], [1.0, 0.0]], crank=1.0, follower=1.0)
    (lo,) = loops(fb)
    assert lo.half == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u = loop_parameter(lo, np.array([0.0, 0.0, np.nan]), np.array([1.0, -1.0, 1.0]))
    assert u[:2].tolist() == [0.0, 0.0] and np.isnan(u[2])
