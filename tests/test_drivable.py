"""Drivable arcs, the driven pivot and closest poses on one arc (pipeline.drivable), against brute
force and finite differences, and the drivable synthesis on known and generated tasks."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from pipeline.circuits import transmission_angles
from pipeline.closest import closest_poses, metric_constants
from pipeline.drivable import (
    _sq_dist,
    arc_closest,
    arcs,
    crank_labels,
    driven,
    judge,
    swapped,
    transmission_extremes,
)
from pipeline.errors import InputError
from pipeline.evolution import end_rows
from pipeline.fourbar import FourBar, configuration
from pipeline.metric import Metric
from pipeline.se2 import to_affine
from pipeline.synthesis import pose_errors, synthesize
from pipeline.task import builtin_task_path, load_task, task_from_json

CORPUS = os.path.join(os.path.dirname(__file__), "data", "drivable_corpus.json")
#: Share of the stored corpus that the default synthesis must solve exactly and drivably.
CORPUS_RATE = 0.95
#: Exact: position RMS within this fraction of the size.
EXACT = 1e-6


def _random_fourbar(rng: np.random.Generator) -> FourBar:
    return FourBar(rng.normal(size=(2, 2)), rng.normal(size=(2, 2)), abs(rng.normal()) + 0.3,
                   abs(rng.normal()) + 0.3)


def _with_open_arc(rng: np.random.Generator, mu_min: float):
    """A random four-bar (:func:`_random_fourbar`, drawn until one has one) and its first open arc."""
    while True:
        fb = _random_fourbar(rng)
        open_arcs = [a for a in arcs(fb, mu_min) if not a.closed]
        if open_arcs:
            return fb, open_arcs[0]


def _dense(fb: FourBar, arc, n: int) -> np.ndarray:
    return np.linspace(arc.lo, arc.hi, n, endpoint=not arc.closed)


@pytest.mark.parametrize("mu_deg", [0.0, 20.0, 40.0])
def test_arcs_are_exactly_where_the_transmission_angle_is_within_bounds(mu_deg):
    rng = np.random.default_rng(int(mu_deg) + 1)
    mu0 = math.radians(mu_deg)
    phi = np.linspace(-np.pi, np.pi, 4001)
    for _ in range(100):
        fb = _random_fourbar(rng)
        mu = transmission_angles(fb, phi, np.ones_like(phi))
        inside = (mu >= mu0 + 1e-7) & (mu <= np.pi - mu0 - 1e-7)
        outside = ~((mu >= mu0 - 1e-7) & (mu <= np.pi - mu0 + 1e-7)) | ~np.isfinite(mu)
        for sigma in (1.0, -1.0):
            on = np.zeros(len(phi), dtype=int)
            for a in arcs(fb, mu0):
                if a.sigma == sigma:
                    on += a.contains(phi, 0.0)[0]
            assert np.all(on <= 1)  # the arcs of one sign do not overlap
            assert np.all(on[inside] == 1) and np.all(on[outside] == 0)
        for a in arcs(fb, mu0):  # every configuration of an arc assembles, at the arc's sign
            x = _dense(fb, a, 300)[1:-1]  # (at a dead-point end σ is rounding)
            cfg = configuration(fb, x, a.sigma)
            assert np.all(cfg.valid)
            _, sig = crank_labels(fb, cfg.pose)
            assert np.all((sig == a.sigma) | (sig == 0))


def test_transmission_extremes_against_dense_sampling():
    rng = np.random.default_rng(3)
    for _ in range(200):
        fb = _random_fourbar(rng)
        for a in arcs(fb, math.radians(10.0)):
            lo = a.lo + rng.uniform(0, 0.5) * (a.hi - a.lo)
            hi = lo + rng.uniform(0, 1) * (a.hi - lo)
            x = np.linspace(lo, hi, 20001)
            mu = transmission_angles(fb, x, np.full_like(x, a.sigma))
            got = transmission_extremes(fb, lo, hi)
            assert got[0] == pytest.approx(mu.min(), abs=1e-6) and got[1] == pytest.approx(mu.max(), abs=1e-6)


def test_arc_closest_matches_a_dense_brute_force_for_unordered_targets():
    rng = np.random.default_rng(4)
    mu0 = math.radians(30.0)
    checked = 0
    for _ in range(60):
        fb = _random_fourbar(rng)
        q = np.column_stack([rng.normal(size=(6, 2)) * 0.5, rng.uniform(-1, 1, 6)])
        m = Metric.default_for(q)
        got = arc_closest(fb, q, m, mu0, False)
        Yq = m.coords(to_affine(q)).reshape(-1, 6)
        best = np.inf
        for pivot in ("A0", "B0"):
            f = driven(fb, pivot)
            for a in arcs(f, mu0):
                Y = m.coords(to_affine(configuration(f, _dense(f, a, 8001), a.sigma).pose)).reshape(-1, 6)
                best = min(best, float(np.sum(np.min(np.sum((Yq[:, None] - Y[None]) ** 2, -1), axis=1))))
        if got is None:
            assert not np.isfinite(best)
            continue
        checked += 1
        assert got.cost <= best * (1 + 1e-9) + 1e-12  # never worse than the dense samples
        assert got.cost >= best * (1 - 1e-4)  # and a refinement of them, not something else
        ph, sg = crank_labels(got.fourbar, got.closest.pose)
        assert judge(got.fourbar, ph, sg, mu0, False).drivable
    assert checked > 30


def test_arc_closest_in_order_is_close_to_a_dense_dynamic_programme_and_drivable():
    rng = np.random.default_rng(5)
    mu0 = math.radians(30.0)
    for _ in range(40):
        fb = _random_fourbar(rng)
        q = np.column_stack([rng.normal(size=(5, 2)) * 0.5, rng.uniform(-1, 1, 5)])
        m = Metric.default_for(q)
        got = arc_closest(fb, q, m, mu0, True)
        if got is None:
            continue
        Yq = m.coords(to_affine(q)).reshape(-1, 6)
        best = np.inf
        for pivot in ("A0", "B0"):
            f = driven(fb, pivot)
            for a in arcs(f, mu0):
                if a.closed:
                    continue
                Y = m.coords(to_affine(configuration(f, _dense(f, a, 3001), a.sigma).pose)).reshape(-1, 6)
                D2 = np.sum((Yq[:, None] - Y[None]) ** 2, -1)
                for M in (D2, D2[:, ::-1]):
                    cost = M[0].copy()
                    for j in range(1, len(q)):
                        cost = np.minimum.accumulate(cost) + M[j]
                    best = min(best, float(cost.min()))
        if np.isfinite(best):
            assert got.cost <= best * (1 + 2e-3) + 1e-12
        ph, sg = crank_labels(got.fourbar, got.closest.pose)
        assert judge(got.fourbar, ph, sg, mu0, True).drivable


def test_poses_on_an_arc_are_their_own_closest_poses_to_rounding():
    rng = np.random.default_rng(6)
    mu0 = math.radians(30.0)
    for _ in range(20):
        fb, a = _with_open_arc(rng, mu0)
        x = np.sort(rng.uniform(a.lo, a.hi, 7))
        q = configuration(fb, x, a.sigma).pose
        got = arc_closest(fb, q, Metric.default_for(q), mu0, True)
        assert np.max(got.closest.distance) < 1e-12 * fb.size


def test_the_refinements_derivatives_match_central_differences():
    """The analytic first and second crank-angle derivatives of the squared distance along an arc
    (the kernel's Newton refinement) against central differences, on random four-bars and targets."""
    rng = np.random.default_rng(8)
    metric = Metric.from_points(np.array([[0.0, 0.0], [0.4, 0.1], [0.1, 0.5]]))
    M, J, cbar = metric_constants(metric)
    h = 1e-4
    for _ in range(200):
        fb, a = _with_open_arc(rng, math.radians(10.0))
        phi = rng.uniform(a.lo + 0.05 * (a.hi - a.lo), a.hi - 0.05 * (a.hi - a.lo))
        pins = [complex(*p) for p in (*fb.ground.tolist(), *fb.coupler.tolist())]
        q = rng.normal(size=3)
        cq, rq = complex(q[0], q[1]) + complex(math.cos(q[2]), math.sin(q[2])) * cbar, complex(
            math.cos(q[2]), math.sin(q[2]))

        args = (*pins, fb.crank, fb.follower, M, J, cbar, a.sigma)

        def f(x, k=0, args=args, cq=cq, rq=rq):
            return _sq_dist(*args, x, cq, rq)[k]

        f0, f1, f2 = (f(phi, k) for k in range(3))
        scale = abs(f0) + abs(f1) + abs(f2) + 1.0
        assert abs(f1 - (f(phi + h) - f(phi - h)) / (2 * h)) < 1e-6 * scale
        assert abs(f2 - (f(phi + h) - 2 * f0 + f(phi - h)) / h**2) < 1e-4 * scale
        assert abs(f2 - (f(phi + h / 10, 1) - f(phi - h / 10, 1)) / (h / 5)) < 1e-6 * scale
        # and the distance is the metric's, at the pose of the arc
        pose = configuration(fb, phi, a.sigma).pose
        assert abs(math.sqrt(f0) - metric.distance(pose, q)) < 1e-10 * (1.0 + math.sqrt(f0))


def test_arc_closest_reports_the_configurations_of_its_crank_angles():
    rng = np.random.default_rng(9)
    done = 0
    while done < 30:
        fb = _random_fourbar(rng)
        q = np.column_stack([rng.normal(size=(6, 2)), rng.uniform(-np.pi, np.pi, 6)])
        for ordered in (False, True):
            got = arc_closest(fb, q, Metric.default_for(q), math.radians(20.0), ordered)
            if got is None:
                continue
            ref = configuration(got.fourbar, got.closest.crank_angle, got.arc.sigma).pose
            assert np.allclose(got.closest.pose[:, :2], ref[:, :2], atol=1e-12 * fb.size)
            assert np.allclose(np.angle(np.exp(1j * (got.closest.pose[:, 2] - ref[:, 2]))), 0.0, atol=1e-12)
            d = Metric.default_for(q).distance(got.closest.pose, q)
            assert np.allclose(got.closest.distance, d, rtol=1e-9, atol=1e-12 * fb.size)
            done += 1


def test_an_out_of_order_or_two_branch_set_is_not_drivable():
    fb = FourBar(np.array([[0.0, 0.0], [1.0, 0.2]]), np.array([[0.3, 0.5], [0.9, 0.1]]), 0.4, 0.9)
    mu0 = math.radians(30.0)
    a = [x for x in arcs(fb, mu0)][0]
    x = np.linspace(a.lo + 0.1, min(a.hi, a.lo + 3.0), 5)
    assert judge(fb, x, np.full(5, a.sigma), mu0, True).drivable
    assert judge(fb, x[::-1], np.full(5, a.sigma), mu0, True).drivable  # the other crank direction
    assert not judge(fb, x[[0, 2, 1, 3, 4]], np.full(5, a.sigma), mu0, True).drivable
    assert judge(fb, x[[0, 2, 1, 3, 4]], np.full(5, a.sigma), mu0, False).drivable
    assert not judge(fb, x, np.array([1, 1, -1, 1, 1.0]) * a.sigma, mu0, False).drivable


@pytest.mark.parametrize("unit", [1.0, 1e6, 1e8])
def test_end_rows_move_the_pose_with_the_end_of_its_arc(unit):
    """``end_rows`` against central differences of the end configuration of the perturbed arc; also
    for a linkage 1e8 long, where the rows of the pin constraints (lengths²) swamped the rotation rows
    in the elimination (non-finite rows) before the rows were scaled."""
    rng = np.random.default_rng(7)
    for mu_deg in (30.0, 0.0):
        mu0 = math.radians(mu_deg)
        for _ in range(12):
            fb, a = _with_open_arc(rng, mu0)
            fb = FourBar.from_params(fb.params * unit)  # every parameter is a length
            m = Metric.from_points(rng.normal(size=(4, 2)) * unit)
            L = m.L
            for end in ("lo", "hi"):
                phi = getattr(a, end)
                kind = a.lo_end if end == "lo" else a.hi_end
                X = to_affine(_end_pose(fb, phi, a.sigma, kind))
                J, _, finite = end_rows(fb, X, [kind], m.coords(X).reshape(1, 6), L, np.linalg.inv(L).T, mu0)
                assert finite and np.all(np.isfinite(J))
                s, eps = fb.params, 1e-6 * unit
                fd = np.zeros((6, 10))
                for k in range(10):
                    ys = []
                    for sg in (1.0, -1.0):
                        f = FourBar.from_params(s + sg * eps * np.eye(10)[k])
                        b = min((b for b in arcs(f, mu0) if not b.closed and b.sigma == a.sigma),
                                key=lambda b: abs(getattr(b, end) - phi))
                        pose = _end_pose(f, getattr(b, end), a.sigma, kind)
                        ys.append(m.coords(to_affine(pose)).reshape(6))
                    fd[:, k] = (ys[0] - ys[1]) / (2 * eps)
                assert np.max(np.abs(J[0] - fd)) <= 1e-5 * np.max(np.abs(fd))


def _end_pose(fb: FourBar, phi: float, sigma: float, kind: str) -> np.ndarray:
    """The configuration at an arc end; at a dead point with the pin height exactly 0 (the general
    formula takes the square root of a rounding error there)."""
    if kind != "dead":
        return configuration(fb, np.array([phi]), sigma).pose
    A0, B0 = complex(*fb.ground[0]), complex(*fb.ground[1])
    a, b = complex(*fb.coupler[0]), complex(*fb.coupler[1])
    A = A0 + fb.crank * np.exp(1j * phi)
    v = B0 - A
    e, h = abs(v), fb.coupler_length
    B = A + v / e * (h * h - fb.follower**2 + e * e) / (2 * e)
    rot = (B - A) * np.conj(b - a) / h**2
    t = A - rot * a
    return np.array([[t.real, t.imag, np.angle(rot)]])


def test_the_synthesis_drives_the_other_pivot_when_the_task_was_made_that_way():
    """Poses on a drivable arc of a four-bar driven at its B0, where driving its A0 is not drivable:
    the result is exact, drivable, and its crank pivot A0 is the generating four-bar's B0."""
    rng = np.random.default_rng(11)
    mu = math.radians(40.0)
    while True:
        true = _random_fourbar(rng)
        other = swapped(true)  # the crank at the true B0
        pieces = [a for a in arcs(other, mu) if not a.closed and a.hi - a.lo > 1.0]
        if not pieces:
            continue
        a = pieces[0]
        x = np.linspace(a.lo + 0.1 * (a.hi - a.lo), a.hi - 0.1 * (a.hi - a.lo), 9)
        poses = configuration(other, x, a.sigma).pose
        if not judge(true, *crank_labels(true, poses), math.radians(30.0), True).drivable:
            break
    task = task_from_json({"name": "b0", "poses": poses.tolist(), "ordered": True})
    res = synthesize(task, starts=8, seed=0)
    assert res.feasible
    assert pose_errors(task.poses, res.closest).position_rms <= EXACT * true.size
    assert np.allclose(res.fourbar.ground[0], true.ground[1], atol=1e-6 * true.size)


#: Seven poses on a drivable arc of a rocker-crank that either pivot can drive (transmission margin
#: 47.63° driving its A0, 47.36° its B0): an exact task whose answer is one four-bar in two orientations.
EITHER_PIVOT_POSES = [
    [1.4519517729779448, 2.167231660159214, -3.0092060742775226],
    [1.3439186244349566, 2.302670911724965, -3.0236050804998866],
    [1.1470047290543823, 2.394107700890782, -2.999550344736278],
    [0.9361080783934508, 2.416102401056825, -2.951481875767799],
    [0.6689642458468485, 2.379586212936148, -2.872711826270237],
    [0.5172288542921843, 2.3316172557260173, -2.8200532699817016],
    [0.35083396111310994, 2.2550474594019967, -2.7544977642990287],
]


@pytest.mark.parametrize(("turn_deg", "shift"), [(0.0, 0.0), (137.0, 0.0), (0.0, 1e4), (137.0, 1e4)])
def test_an_exact_answer_drives_the_better_pivot_wherever_the_task_lies(turn_deg, shift):
    """The same exact task turned and moved far from the origin: each answer is exact, drives the
    pivot that :func:`pipeline.drivable.best_pivot` rates better at its closest poses, and is the same
    linkage (crank and follower lengths) as the others. Both orientations of an exact answer fit to
    rounding, and which one rounded lower used to decide: the turned and the moved copies came back
    driven at the worse pivot (a crank-rocker instead of the rocker-crank)."""
    from pipeline.drivable import best_pivot, drivability_by_pivot

    q = np.array(EITHER_PIVOT_POSES)
    c, s = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
    moved = np.column_stack([c * q[:, 0] - s * q[:, 1] + shift, s * q[:, 0] + c * q[:, 1],
                             q[:, 2] + math.radians(turn_deg)])
    task = task_from_json({"name": "either", "poses": moved.tolist(), "ordered": True})
    res = synthesize(task, starts=8, seed=0)
    mu = math.radians(30.0)
    by_pivot = drivability_by_pivot(res.fourbar, res.closest.pose, mu, True)
    assert res.feasible and all(d.drivable for d in by_pivot.values())
    assert pose_errors(task.poses, res.closest).position_rms <= 1e-9 * (task.scale + shift)
    assert best_pivot(by_pivot) == "A0"
    assert res.fourbar.crank == pytest.approx(1.8412001822079525, rel=1e-6)
    assert res.fourbar.follower == pytest.approx(0.8298504506241373, rel=1e-6)


def test_a_pinned_driver_is_validated_and_kept():
    base = {"name": "t", "poses": [[0, 0, 0], [1, 0, 0.1], [2, 0.5, 0.2]]}
    with pytest.raises(InputError) as e:
        task_from_json({**base, "driver": "C0"})
    assert e.value.field == "driver"
    assert task_from_json({**base, "driver": "B0"}).to_json()["driver"] == "B0"


def test_default_hsieh_synthesis_is_drivable_over_its_whole_working_range():
    task = load_task(builtin_task_path("hsieh2017-9"))
    res = synthesize(task, starts=32, seed=0)
    assert res.feasible
    dv = judge(res.fourbar, *crank_labels(res.fourbar, res.closest.pose), math.radians(30.0), True)
    assert dv.drivable and dv.transmission is not None
    lo, hi = dv.transmission
    assert math.degrees(lo) >= 30.0 - 1e-6 and math.degrees(hi) <= 150.0 + 1e-6
    # between the targets too: sample the working range
    a, b = dv.range
    x = np.linspace(a, b, 2001)
    mu = np.degrees(transmission_angles(res.fourbar, x, np.full_like(x, dv.arc.sigma)))
    assert mu.min() >= 30.0 - 1e-6 and mu.max() <= 150.0 + 1e-6
    assert pose_errors(task.poses, res.closest).position_rms <= 0.21
    # every closest pose is a pose of the motion, and its global closest pose is no farther
    glob = closest_poses(res.fourbar, task.poses, task.metric)
    assert np.all(glob.distance <= res.closest.distance + 1e-12)


def test_figure3_default_synthesis_finds_a_drivable_answer_below_the_bar():
    task = load_task(builtin_task_path("figure3-5"))
    res = synthesize(task, starts=32, seed=0)
    assert res.feasible and res.errors.metric_rms <= 0.29


def test_the_stored_corpus_is_what_its_generator_makes_and_is_solved_at_the_rate():
    from pipeline.bench.drivable import make_corpus, solve

    with open(CORPUS, encoding="utf-8") as fh:
        stored = json.load(fh)
    assert len(stored["tasks"]) >= 40
    again = make_corpus(stored["seed"], stored["count"])
    assert [t["poses"] for t in again["tasks"]] == [t["poses"] for t in stored["tasks"]]
    solved = 0
    for t in stored["tasks"]:
        r = solve(task_from_json(t))
        solved += r["exact"] and r["feasible"]
    assert solved >= CORPUS_RATE * len(stored["tasks"])


def test_the_reported_working_range_starts_within_half_a_turn_of_zero() -> None:
    """The working range is unwrapped (380° → 700° after a full turn of the crank): reported shifted
    by whole turns, the sweep kept, and no −0."""
    from pipeline.drivable import Drivability

    def rng(a: float, b: float) -> list[float]:
        return Drivability(True, 0.5, range=(math.radians(a), math.radians(b))).to_json()["working_range_deg"]

    assert rng(380.0, 700.0) == pytest.approx([20.0, 340.0])
    assert rng(51.4, -234.5) == pytest.approx([51.4, -234.5])
    assert rng(-530.0, -400.0) == pytest.approx([-170.0, -40.0])
    assert str(rng(-0.0, 90.0)[0]) == "0.0"


def test_the_reported_circuit_of_arc_closest_poses_is_the_circuit_not_the_arc() -> None:
    """``arc_closest`` numbers its poses by arc (what the synthesis needs); a report's ``circuit`` is
    the index in ``loops``: a double-rocker's targets on its circuit 1 were reported on "circuit 3"."""
    from pipeline.fourbar import circuit_of

    rng = np.random.default_rng(11)
    seen = 0
    for _ in range(200):
        fb = _random_fourbar(rng)
        q = np.column_stack([rng.normal(size=(5, 2)), rng.uniform(-np.pi, np.pi, 5)])
        ac = arc_closest(fb, q, Metric.default_for(q), math.radians(20.0), False, driver="A0")
        if ac is None:
            continue
        c = ac.on_circuits()
        truth = circuit_of(ac.fourbar, c.crank_angle, c.sigma)
        assert np.array_equal(c.circuit, truth) and np.all(truth >= 0)
        assert np.array_equal(c.pose, ac.closest.pose)
        seen += int(np.any(ac.closest.circuit != truth))
    assert seen  # arcs numbered otherwise than their circuits were met


def test_end_rows_say_whether_their_numbers_are_finite() -> None:
    """The flag the evolution trusts instead of looking at the rows again: False as soon as one number
    is not finite (here a pose with NaN), True for a regular end system."""
    rng = np.random.default_rng(3)
    fb, a = _with_open_arc(rng, math.radians(30.0))
    m = Metric.from_points(rng.normal(size=(4, 2)))
    X = to_affine(_end_pose(fb, a.lo, a.sigma, a.lo_end))
    args = (m.coords(X).reshape(1, 6), m.L, np.linalg.inv(m.L).T, math.radians(30.0))
    A, b, finite = end_rows(fb, X, [a.lo_end], *args)
    assert finite and np.all(np.isfinite(A)) and np.all(np.isfinite(b))
    bad = X.copy()
    bad[0, 0, 2] = np.nan
    A, b, finite = end_rows(fb, bad, [a.lo_end], *args)
    assert not finite and not (np.all(np.isfinite(A)) and np.all(np.isfinite(b)))
