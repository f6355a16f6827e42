"""The four-bar (SPEC §1, §6): JSON form, Grashof type, motion satisfying both circle constraints,
and the circuit structure of loops() against the independent circuit label of SPEC §6."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fourbars import SHORTEST, TYPES, place, random_fourbar
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.fourbar import (
    FourBar,
    Grashof,
    circuit_of,
    configuration,
    crank_turns_fully,
    grashof,
    loops,
    sample_motion,
)

#: Circle constraints hold to this, times the linkage size.
CONSTRAINT_TOL = 1e-12
SETTINGS = settings(derandomize=True, max_examples=60, deadline=None)


def _c(p):
    return p[..., 0] + 1j * p[..., 1]


@SETTINGS
@given(st.integers(0, 2**31), st.sampled_from(TYPES))
def test_every_valid_motion_sample_satisfies_both_circle_constraints(seed, kind):
    rng = np.random.default_rng(seed)
    fb = random_fourbar(rng, kind)
    phi = rng.uniform(-4, 4, 400)
    sigma = rng.choice([-1.0, 1.0], 400)
    # include the dead points themselves, where rounding is worst
    dead = [d for lo in loops(fb) for d in lo.dead_points]
    phi = np.r_[phi, dead, dead]
    sigma = np.r_[sigma, np.ones(len(dead)), -np.ones(len(dead))]
    c = configuration(fb, phi, sigma)
    assert c.valid.any()
    a, b = _c(fb.coupler)
    A0, B0 = _c(fb.ground)
    p = c.pose[c.valid]
    rot = np.exp(1j * p[:, 2])
    t = p[:, 0] + 1j * p[:, 1]
    Xa, Xb = t + rot * a, t + rot * b
    tol = CONSTRAINT_TOL * fb.size
    assert np.max(np.abs(np.abs(Xa - A0) - fb.crank)) <= tol
    assert np.max(np.abs(np.abs(Xb - B0) - fb.follower)) <= tol
    assert np.max(np.abs(Xa - c.A[c.valid])) <= tol
    assert np.max(np.abs(Xb - c.B[c.valid])) <= tol
    # and invalid exactly where the circles cannot meet: |h − ρ2| ≤ |A − B0| ≤ h + ρ2
    e = np.abs(c.A - B0)
    h, r2 = fb.coupler_length, fb.follower
    clear = (e < h + r2 - 1e-9 * fb.size) & (e > abs(h - r2) + 1e-9 * fb.size)
    far = (e > h + r2 + 1e-9 * fb.size) | (e < abs(h - r2) - 1e-9 * fb.size)
    assert np.all(c.valid[clear]) and not np.any(c.valid[far])
    assert np.all(np.isnan(c.pose[~c.valid]))


def _joint_sign(P, J, Q):
    """Sign of the angle at joint J between the links to P and Q."""
    return np.sign(np.imag(np.conj(P - J) * (Q - J)))


def circuit_label(fb, A, B):
    """SPEC §6: the sign of the angle at a joint not on the shortest link (the first such joint)."""
    A0, B0 = _c(fb.ground)
    joints = {  # joint: (its links' other ends), the two links it joins
        "A0": ((B0, A), {"ground", "crank"}),
        "A": ((A0, B), {"crank", "coupler"}),
        "B": ((A, B0), {"coupler", "follower"}),
        "B0": ((B, A0), {"follower", "ground"}),
    }
    lens = fb.lengths
    short = min(lens, key=lambda k: lens[k])
    signs = []
    for name, ((P, Q), links) in joints.items():
        if short in links:
            continue
        J = {"A0": A0, "B0": B0, "A": A, "B": B}[name]
        signs.append(_joint_sign(P, J, Q))
    return signs  # two joints not on the shortest link


@pytest.mark.parametrize("kind", list(SHORTEST))
def test_loops_are_the_circuits_of_the_spec_label_for_every_grashof_type(kind):
    rng = np.random.default_rng(list(SHORTEST).index(kind))
    for _ in range(25):
        fb = random_fourbar(rng, kind)
        lp = loops(fb)
        assert len(lp) == 2
        assert crank_turns_fully(fb) == (kind in (Grashof.CRANK_ROCKER, Grashof.DOUBLE_CRANK))
        phi, sigma, loop, _u = sample_motion(fb, 2000)
        c = configuration(fb, phi, sigma)
        assert c.valid.all()
        labels = []
        for i in range(2):
            sel = loop == i
            for s in circuit_label(fb, c.A[sel], c.B[sel]):
                assert np.all(s != 0)
                assert np.all(s == s[0]), "the label changes along one loop"
            labels.append([s[0] for s in circuit_label(fb, c.A[sel], c.B[sel])])
        assert labels[0][0] != labels[1][0] and labels[0][1] != labels[1][1], "loops share a label"
        assert np.array_equal(circuit_of(fb, phi, sigma), loop)
        _assert_loops_are_closed_curves(fb, phi, sigma, loop, len(lp))


def _assert_loops_are_closed_curves(fb, phi, sigma, loop, n_loops):
    """Consecutive samples along each loop (cyclically) are close: each loop is one connected curve."""
    c = configuration(fb, phi, sigma)
    for i in range(n_loops):
        A, B = c.A[loop == i], c.B[loop == i]
        step = np.maximum(np.abs(np.roll(A, -1) - A), np.abs(np.roll(B, -1) - B))
        # 2000 samples: a step of the order of 2π·size/2000 at most (with slack for fast parts)
        assert step.max() < 0.05 * fb.size


def test_non_grashof_four_bars_have_one_loop_through_both_branches():
    rng = np.random.default_rng(7)
    for _ in range(25):
        fb = random_fourbar(rng, Grashof.NON_GRASHOF)
        lp = loops(fb)
        assert len(lp) == 1 and lp[0].kind == "rock"
        phi, sigma, loop, _u = sample_motion(fb, 2000)
        assert set(np.unique(sigma)) == {-1.0, 1.0}
        c = configuration(fb, phi, sigma)
        assert c.valid.all()
        assert np.all(circuit_of(fb, phi, sigma) == 0)
        _assert_loops_are_closed_curves(fb, phi, sigma, loop, 1)
        # the crank stops at the two dead points: just beyond them it does not assemble
        for d in lp[0].dead_points:
            outside = configuration(fb, np.array([d - 1e-6, d + 1e-6]), np.array([1.0, 1.0])).valid
            assert outside.sum() == 1


@pytest.mark.parametrize(
    "lengths, kind",
    [
        ((4.0, 1.0, 3.5, 3.0), Grashof.CRANK_ROCKER),  # g, crank, coupler, follower
        ((1.0, 4.0, 3.5, 3.0), Grashof.DOUBLE_CRANK),
        ((4.0, 3.0, 1.0, 3.5), Grashof.DOUBLE_ROCKER),
        ((4.0, 3.0, 3.5, 1.0), Grashof.ROCKER_CRANK),
        ((4.0, 2.0, 3.0, 2.5), Grashof.NON_GRASHOF),  # 2 + 4 > 3 + 2.5
        ((4.0, 2.0, 3.0, 3.0), Grashof.CHANGE_POINT),  # 2 + 4 = 3 + 3
        ((2.0, 2.0, 2.0, 2.0), Grashof.CHANGE_POINT),  # parallelogram family
    ],
)
def test_grashof_classification_of_known_lengths(lengths, kind):
    fb = place(np.random.default_rng(0), *lengths)
    assert grashof(fb) == kind
    assert np.allclose([fb.ground_length, fb.crank, fb.coupler_length, fb.follower], lengths)


@pytest.mark.parametrize("kind", TYPES)
def test_crank_assembly_range_matches_the_grashof_type(kind):
    rng = np.random.default_rng(3)
    for _ in range(10):
        fb = random_fourbar(rng, kind)
        phi = np.linspace(-np.pi, np.pi, 4001)
        frac = configuration(fb, phi, np.ones_like(phi)).valid.mean()
        full = kind in (Grashof.CRANK_ROCKER, Grashof.DOUBLE_CRANK)
        assert (frac == 1.0) == full


def test_json_round_trip_and_params():
    rng = np.random.default_rng(11)
    for kind in TYPES:
        fb = random_fourbar(rng, kind)
        text = json.dumps(fb.to_json())
        back = FourBar.from_json(json.loads(text))
        assert np.array_equal(back.params, fb.params)
        assert np.array_equal(FourBar.from_params(fb.params).params, fb.params)
    s = np.arange(1.0, 11.0)
    fb = FourBar.from_params(s)
    assert fb.to_json() == {"ground": [[3.0, 4.0], [8.0, 9.0]], "coupler": [[1.0, 2.0], [6.0, 7.0]],
                            "crank": 5.0, "follower": 10.0}


GOOD = {"ground": [[0, 0], [4, 0]], "coupler": [[0, 0], [3, 1]], "crank": 1.0, "follower": 3.0}


@pytest.mark.parametrize(
    "change, field",
    [
        ({"crank": -1.0}, "fourbar.crank"),
        ({"crank": 0}, "fourbar.crank"),
        ({"follower": float("nan")}, "fourbar.follower"),
        ({"follower": float("inf")}, "fourbar.follower"),
        ({"follower": "2"}, "fourbar.follower"),
        ({"crank": True}, "fourbar.crank"),
        ({"crank": 1e12}, "fourbar.crank"),
        ({"ground": [[0, 0], [0, 0]]}, "fourbar.ground"),
        ({"ground": [[0, 0], [1, float("nan")]]}, "fourbar.ground"),
        ({"ground": [[0, 0]]}, "fourbar.ground"),
        ({"ground": [[0, 0], [1, "x"]]}, "fourbar.ground"),
        ({"ground": [[0, True], [1, 0]]}, "fourbar.ground"),
        ({"ground": [["0", "0"], ["1.5", "0"]]}, "fourbar.ground"),  # (read as numbers before)
        ({"coupler": [[0.2, "0.1"], [1, 1]]}, "fourbar.coupler"),
        ({"coupler": [[1, 1], [1, 1]]}, "fourbar.coupler"),
        ({"coupler": [[1, 1], [1, 1, 2]]}, "fourbar.coupler"),
        ({"coupler": None}, "fourbar.coupler"),
        ({"crank": None}, "fourbar.crank"),
    ],
)
def test_invalid_four_bars_name_the_field(change, field):
    obj = {**GOOD, **change}
    with pytest.raises(InputError) as e:
        FourBar.from_json(obj)
    assert e.value.field == field


@pytest.mark.parametrize("missing", ["ground", "coupler", "crank", "follower"])
def test_missing_keys_are_named(missing):
    obj = {k: v for k, v in GOOD.items() if k != missing}
    with pytest.raises(InputError) as e:
        FourBar.from_json(obj)
    assert e.value.field == f"fourbar.{missing}"


def test_non_object_is_rejected():
    for bad in ([1, 2], "fourbar", None, 3):
        with pytest.raises(InputError):
            FourBar.from_json(bad)


def test_a_four_bar_comes_back_from_a_worker_read_only():
    """Pickled to and from a worker process: the same four-bar, its arrays and parameters read-only
    again (a writable copy would be another signature for the compiled kernels to compile)."""
    import pickle

    fb = FourBar.from_params(np.arange(10.0) + 1.0)
    assert not fb.params.flags.writeable
    back = pickle.loads(pickle.dumps(fb, protocol=4))
    assert back.to_json() == fb.to_json() and np.array_equal(back.params, fb.params)
    assert not (back.params.flags.writeable or back.ground.flags.writeable or back.coupler.flags.writeable)


def test_loops_of_a_four_bar_too_small_or_too_large_for_products_of_its_lengths() -> None:
    """``2 g ρ1`` underflows for lengths of 1e-300 (ZeroDivisionError out of ``fourbar check``) and
    overflows for 1e200: the cosines are then taken in units of the longest link, the same loops as
    the four-bar at unit size. Coincident ground pivots assemble everywhere or nowhere."""
    from pipeline.fourbar import loops

    unit = FourBar(ground=[[0.0, 0.0], [1.0, 0.2]], coupler=[[0.3, 0.5], [0.9, 0.1]], crank=0.4, follower=0.9)
    for scale in (1e-300, 1e200):
        fb = FourBar.from_params(unit.params * scale)
        got, want = loops(fb), loops(unit)
        assert [(lp.kind, lp.sigma) for lp in got] == [(lp.kind, lp.sigma) for lp in want]
        assert np.allclose([(lp.start, lp.half) for lp in got], [(lp.start, lp.half) for lp in want])
    same = dict(ground=[[0.0, 0.0], [0.0, 0.0]], coupler=[[0.0, 0.0], [1.0, 0.0]], crank=1.0)
    assert [lp.kind for lp in loops(FourBar(**same, follower=1.0))] == ["full", "full"]
    assert loops(FourBar(**same, follower=3.0)) == []
