"""Penalty rows (SPEC §5, eq. (4)–(5)): gradients against finite differences, shapes of α and w, the
direction the rows push, settings validation, and feasibility."""

from __future__ import annotations

import numpy as np
import pytest
from fourbars import TYPES, random_fourbar

from pipeline.circuits import folding_margins, transmission_angles
from pipeline.closest import ClosestPoses, closest_poses
from pipeline.errors import InputError
from pipeline.fourbar import FourBar, Grashof, configuration, crank_turns_fully, loops
from pipeline.metric import Metric
from pipeline.penalties import (
    PenaltySettings,
    activator,
    cos_transmission,
    crank_quantities,
    dead_point_quantity,
    feasible,
    folding_quantities,
    following_quantities,
    length_quantities,
    penalty_rows,
    penalty_value,
    violations,
)

FD_STEP = 1e-6
FD_TOL = 1e-6  # relative to the gradient's size


def _fd(f, s0: np.ndarray) -> np.ndarray:
    cols = []
    for i in range(10):
        e = np.zeros(10)
        e[i] = FD_STEP
        cols.append((f(FourBar.from_params(s0 + e)) - f(FourBar.from_params(s0 - e))) / (2 * FD_STEP))
    return np.stack(cols, axis=-1)


QUANTITIES = {
    "folding": lambda fb, phi: folding_quantities(fb),
    "transmission": lambda fb, phi: cos_transmission(fb, phi),
    "crank": lambda fb, phi: crank_quantities(fb),
    "dead_point": lambda fb, phi: dead_point_quantity(fb, phi),
    "lengths": lambda fb, phi: length_quantities(fb, {"ground": 0.5, "coupler": 0.4},
                                                 {"crank": 5.0, "follower": 6.0})[:2],
}


@pytest.mark.parametrize("name", QUANTITIES)
@pytest.mark.parametrize("kind", TYPES)
def test_analytic_gradients_match_central_differences(name, kind):
    rng = np.random.default_rng(11)
    fb = random_fourbar(rng, kind)
    phi = np.array([lo.crank(0.3)[0] for lo in loops(fb)] + [lo.crank(0.8)[0] for lo in loops(fb)])
    q = QUANTITIES[name]
    C, dC = q(fb, phi)
    num = _fd(lambda f: q(f, phi)[0], fb.params)
    assert np.allclose(dC, num, atol=FD_TOL * max(1.0, np.abs(num).max()))


def test_quantities_agree_with_their_definitions():
    fb = random_fourbar(np.random.default_rng(12), Grashof.DOUBLE_ROCKER)
    assert np.allclose(folding_quantities(fb)[0], folding_margins(fb))
    lo = loops(fb)[0]
    phi, sig = lo.crank(np.linspace(0.05, 0.95, 9))
    mu = np.arccos(np.clip(cos_transmission(fb, phi)[0], -1, 1))
    assert np.allclose(mu, transmission_angles(fb, phi, sig))
    # q = sin² of the angle at the crank pin between A→B0 and A→B
    cfg = configuration(fb, phi, sig)
    B0 = complex(*fb.ground[1])
    s = np.imag(np.conj(B0 - cfg.A) * (cfg.B - cfg.A)) / (np.abs(B0 - cfg.A) * np.abs(cfg.B - cfg.A))
    assert np.allclose(dead_point_quantity(fb, phi)[0], s**2)
    # the crank quantities are both ≥ 0 exactly when the crank turns fully
    for kind in TYPES:
        f = random_fourbar(np.random.default_rng(13), kind)
        assert bool(np.all(crank_quantities(f)[0] >= 0)) == crank_turns_fully(f)


def test_activator_and_penalty_have_the_shape_of_figure_2():
    delta, offset = 0.01, 0.04
    C = np.linspace(-0.02, 0.08, 2001)
    a = activator(C, delta, offset)
    w = penalty_value(C, delta, offset, 1.0)
    assert np.all(a[C <= delta] == 1.0) and np.all(a[C >= delta + offset] == 0.0)
    assert np.all(np.diff(a) <= 1e-15)  # falls monotonically
    assert np.all(w[C < delta + offset] > 0) and np.all(w[C >= delta + offset] == 0)
    # smooth (C¹ at both ends): the slope of α tends to 0 there
    da = np.gradient(a, C)
    edge = (np.abs(C - delta) < 1e-4) | (np.abs(C - delta - offset) < 1e-4)
    assert np.all(np.abs(da[edge]) < 0.05 / offset)


def _closest_on(fb: FourBar, loop: int, u: np.ndarray) -> ClosestPoses:
    lo = loops(fb)[loop]
    phi, sig = lo.crank(u)
    pose = configuration(fb, phi, sig).pose
    return closest_poses(fb, pose, Metric.default_for(pose))


def _flow(fb: FourBar, cl: ClosestPoses, settings: PenaltySettings, steps: int) -> FourBar:
    """Follow only the penalty rows (crank angles held), as the evolution would with no pose rows."""
    for _ in range(steps):
        rows = penalty_rows(fb, cl, settings, 1.0)
        if not rows.names:
            break
        sdot = np.linalg.lstsq(rows.A, rows.b, rcond=None)[0]
        fb = FourBar.from_params(fb.params + sdot)
    return fb


def test_folding_rows_push_a_nearly_folding_four_bar_away_from_folding():
    # g + h = ρ1 + ρ2 + ε: C1 tiny
    fb = FourBar(np.array([[0.0, 0.0], [3.0, 0.0]]), np.array([[0.0, 0.0], [2.0, 0.5]]), 1.0, 0.0)
    h = fb.coupler_length
    fb = FourBar(fb.ground, fb.coupler, 1.0, 3.0 + h - 1.0 - 0.01)
    settings = PenaltySettings.from_json({})
    cl = _closest_on(fb, 0, np.array([0.1, 0.3, 0.6]))
    rows = penalty_rows(fb, cl, settings, 2.0)
    assert rows.names == ["folding:C1"]
    assert rows.A.shape == (1, 10) and rows.b.shape == (1,)
    out = _flow(fb, cl, settings, 20)
    assert folding_margins(out)[0] >= settings.groups["folding"]["delta"]


def test_transmission_rows_raise_the_worst_transmission_angle():
    fb = random_fourbar(np.random.default_rng(21), Grashof.CRANK_ROCKER)
    (lo0, _) = loops(fb)
    u = np.linspace(0, 1, 64, endpoint=False)
    phi, sig = lo0.crank(u)
    mu = np.degrees(transmission_angles(fb, phi, sig))
    worst = np.argsort(np.minimum(mu, 180 - mu))[:2]
    cl = _closest_on(fb, 0, u[worst])
    before = np.degrees(transmission_angles(fb, cl.crank_angle, cl.sigma))
    bound = min(float(np.min(np.minimum(before, 180 - before))) + 10.0, 75.0)
    settings = PenaltySettings.from_json({"folding": False, "transmission": {"min_deg": bound}})
    rows = penalty_rows(fb, cl, settings, 1.0)
    assert rows.names and all(n.startswith("transmission:") for n in rows.names)
    out = _flow(fb, cl, settings, 30)
    after = np.degrees(transmission_angles(out, cl.crank_angle, cl.sigma))
    assert np.min(np.minimum(after, 180 - after)) >= bound - 1e-6


def test_crank_rows_turn_a_rocking_crank_into_a_full_one():
    fb = random_fourbar(np.random.default_rng(22), Grashof.NON_GRASHOF)
    cl = _closest_on(fb, 0, np.array([0.2, 0.3]))
    settings = PenaltySettings.from_json({"folding": False, "crank": True})
    assert {"crank:K1", "crank:K2"} & set(penalty_rows(fb, cl, settings, 1.0).names)
    out = _flow(fb, cl, settings, 40)
    assert crank_turns_fully(out)


def test_branch_rows_pull_a_stray_target_onto_the_main_branch():
    fb = random_fourbar(np.random.default_rng(23), Grashof.NON_GRASHOF)
    cl = _closest_on(fb, 0, np.array([0.15, 0.25, 0.35, 0.9]))  # the last on branch 1
    settings = PenaltySettings.from_json({"folding": False, "branch": True})
    rows = penalty_rows(fb, cl, settings, 1.0)
    assert "branch[3]" in rows.names and "branch[1]" not in rows.names
    # the row asks the stray target's signed dead-point quantity to grow towards and over 0
    q0, dq = dead_point_quantity(fb, cl.crank_angle[3:4])
    i = rows.names.index("branch[3]")
    sdot = np.linalg.lstsq(rows.A[i:i + 1], rows.b[i:i + 1], rcond=None)[0]
    assert -(dq @ sdot)[0] > 0  # σ* σ_j = −1: the signed quantity −q increases


def test_rows_are_scaled_and_inactive_far_from_the_bounds():
    fb = random_fourbar(np.random.default_rng(24), Grashof.CRANK_ROCKER, margin=0.2)
    cl = _closest_on(fb, 0, np.array([0.1, 0.5]))
    rows = penalty_rows(fb, cl, PenaltySettings.from_json({"transmission": {"min_deg": 89.0 - 10.0,
                                                                             "offset_deg": 10.0}}), 1.0)
    rows3 = penalty_rows(fb, cl, PenaltySettings.from_json({"transmission": {"min_deg": 79.0,
                                                                              "offset_deg": 10.0}}), 3.0)
    assert rows.names == rows3.names and np.allclose(3 * rows.A, rows3.A) and np.allclose(3 * rows.b, rows3.b)
    assert penalty_rows(fb, cl, PenaltySettings.from_json({}), 1.0).names == []
    assert penalty_rows(fb, cl, PenaltySettings.off(), 1.0).A.shape == (0, 10)


@pytest.mark.parametrize(("obj", "field"), [
    ({"foldng": {}}, "penalties.foldng"),
    ({"folding": {"delta": -1}}, "penalties.folding.delta"),
    ({"folding": {"offset": 0}}, "penalties.folding.offset"),
    ({"folding": {"delta": [0.1, 0.2]}}, "penalties.folding.delta"),
    ({"transmission": {"min_deg": "30"}}, "penalties.transmission.min_deg"),
    ({"transmission": {"min_deg": 95}}, "penalties.transmission.min_deg"),
    ({"transmission": {"min_deg": 80, "offset_deg": 20}}, "penalties.transmission.offset_deg"),
    ({"transmission": {"minimum": 30}}, "penalties.transmission.minimum"),
    ({"crank": "yes"}, "penalties.crank"),
    ({"branch": {"enabled": 1}}, "penalties.branch.enabled"),
    ({"lengths": {"min": {"rod": 1}}}, "penalties.lengths.min.rod"),
    ({"lengths": {"min": 2, "max": 1}}, "penalties.lengths.min"),
    ({"enabled": "no"}, "penalties.enabled"),
    ({"folding": {"gain": float("nan")}}, "penalties.folding.gain"),
])
def test_bad_settings_name_the_field(obj, field):
    with pytest.raises(InputError) as e:
        PenaltySettings.from_json(obj)
    assert e.value.field == field


def test_settings_defaults_and_shorthands():
    d = PenaltySettings.from_json(None)
    assert d.enabled and d.active_groups() == ["folding"]
    s = PenaltySettings.from_json({"transmission": {"min_deg": 20}, "branch": True, "folding": False})
    assert s.active_groups() == ["transmission", "branch"]
    assert s.groups["transmission"]["min_deg"] == 20 and s.groups["transmission"]["offset_deg"] == 2
    assert not PenaltySettings.off().active_groups()
    assert PenaltySettings.from_json({"enabled": False}).active_groups() == []
    assert PenaltySettings.from_json({"folding": {"delta": [0.1, 0.2, 0.3]}}).groups["folding"]["delta"] == [
        0.1, 0.2, 0.3]


def test_feasible_judges_defects_and_the_enabled_bounds():
    fb = random_fourbar(np.random.default_rng(31), Grashof.CRANK_ROCKER, margin=0.2)
    both = _closest_on(fb, 0, np.array([0.1, 0.4]))
    lo1 = loops(fb)[1]
    phi1, sig1 = lo1.crank(np.array([0.3]))
    pose = np.concatenate([configuration(fb, both.crank_angle, both.sigma).pose,
                           configuration(fb, phi1, sig1).pose])
    two = closest_poses(fb, pose, Metric.default_for(pose))
    on = PenaltySettings.from_json({})
    assert feasible(fb, both, on, ordered=True)
    assert not feasible(fb, two, on, ordered=False) and violations(fb, two, on, False) == ["circuit"]
    assert feasible(fb, two, PenaltySettings.off(), ordered=True)
    mu = np.degrees(transmission_angles(fb, both.crank_angle, both.sigma))
    worst = float(np.min(np.minimum(mu, 180 - mu)))
    tight = PenaltySettings.from_json({"transmission": {"min_deg": min(worst + 1.0, 80.0)}})
    loose = PenaltySettings.from_json({"transmission": {"min_deg": max(worst - 1.0, 0.0)}})
    assert not feasible(fb, both, tight, True) and feasible(fb, both, loose, True)
    rock = random_fourbar(np.random.default_rng(32), Grashof.NON_GRASHOF)
    cl = _closest_on(rock, 0, np.array([0.1, 0.2]))
    assert violations(rock, cl, PenaltySettings.from_json({"crank": True}), False) == ["crank"]


@pytest.mark.parametrize("kind", TYPES)
def test_following_gradients_match_recomputed_closest_poses(kind):
    """Targets on the motion: the closest pose is the target, and the total derivative of μ and of
    the signed crank-pin sine (closest pose sliding along the motion) matches central differences of
    the values at the recomputed closest poses; one target is near a crank dead point."""
    fb = random_fourbar(np.random.default_rng(5), kind)
    lo = loops(fb)[0]
    phi, sig = lo.crank(np.array([0.003, 0.2, 0.45, 0.7]))
    q = configuration(fb, phi, sig).pose
    m = Metric.default_for(q)
    cl = closest_poses(fb, q, m)
    mu, dmu, sa, dsa = following_quantities(fb, cl, np.arange(4), m)

    def values(f: FourBar) -> tuple[np.ndarray, np.ndarray]:
        c = closest_poses(f, q, m, warm_start=cl)
        cfg = configuration(f, c.crank_angle, c.sigma)
        B0 = complex(*f.ground[1])
        s = np.imag(np.conj(B0 - cfg.A) * (cfg.B - cfg.A)) / (np.abs(B0 - cfg.A) * np.abs(cfg.B - cfg.A))
        return transmission_angles(f, c.crank_angle, c.sigma), s

    assert np.allclose(mu, values(fb)[0]) and np.allclose(sa, values(fb)[1])
    num_mu = _fd(lambda f: values(f)[0], fb.params)
    num_sa = _fd(lambda f: values(f)[1], fb.params)
    assert np.allclose(dmu, num_mu, atol=1e-4 * max(1.0, np.abs(num_mu).max()))
    assert np.allclose(dsa, num_sa, atol=1e-4 * max(1.0, np.abs(num_sa).max()))


def test_a_task_that_turns_drivable_mode_off_gets_the_penalty_row_mode():
    """``"drivable": false`` is the documented penalty-row mode (folding, branch and transmission rows,
    :data:`pipeline.penalties.ROW_PENALTIES`): it got the folding and transmission rows but no branch
    row, the task's override being laid over the drivable defaults. The task's own groups still win."""
    from pipeline.penalties import default_settings

    rows = default_settings({"drivable": False})
    assert not rows.drivable and all(rows.on(g) for g in ("folding", "branch", "transmission"))
    assert not default_settings({"drivable": False, "branch": False}).on("branch")
    assert default_settings(None).drivable and not default_settings({"enabled": False}).enabled
