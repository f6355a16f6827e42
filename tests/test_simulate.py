"""The MuJoCo sweep: the simulated coupler pose follows the analytic motion (pipeline.fourbar), a
rocking crank stays on its branch and short of its dead points, warnings are caught, not printed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.fourbar import FourBar, configuration, loops, pins_of_pose, sigma_of
from pipeline.simulate import DEAD_POINT_STOP, _profile, command, crank_stops, simulate, sweep_waypoints
from pipeline.trajectory import Trajectory

#: Along a full sweep the simulated coupler must match the analytic motion to this fraction of the
#: linkage size (the issue's requirement).
POSE_TOL = 1e-5

#: The crank-rocker of the notes (a=.1, b=.35, c=.3, d=.3) with an offset coupler frame.
CRANK_ROCKER = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0.02, -0.01], [0.36, 0.05]], crank=0.1,
                       follower=0.3)
#: The notes' triple rocker (a=.2, b=.25, c=.2, d=.3): dead points at ±127.17°.
TRIPLE_ROCKER = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0.05, 0.02], [0.3, 0.02]], crank=0.2,
                        follower=0.2)


def _pin_error(fb: FourBar, tr: Trajectory, sigma: float) -> float:
    """Largest distance of the simulated moving pivots and coupler origin from the analytic ones at
    the simulated crank angle (a pose error in length units)."""
    cfg = configuration(fb, tr.crank_angle, sigma)
    a_sim, b_sim = pins_of_pose(fb, tr.coupler_pose)
    origin = np.abs((tr.coupler_pose[:, 0] + 1j * tr.coupler_pose[:, 1])
                    - (cfg.pose[:, 0] + 1j * cfg.pose[:, 1]))
    return float(max(np.max(np.abs(a_sim - cfg.A)), np.max(np.abs(b_sim - cfg.B)), np.max(origin)))


@pytest.mark.parametrize("sigma", [1.0, -1.0])
def test_full_sweep_of_a_crank_rocker_matches_the_analytic_motion(sigma):
    fb = CRANK_ROCKER
    tr = simulate(fb, 0.7, sigma)
    assert tr.steps == 2001 and tr.warnings == {}
    assert tr.crank_angle[-1] == pytest.approx(0.7 + 2 * math.pi, abs=1e-3)  # one full turn
    assert _pin_error(fb, tr, sigma) <= POSE_TOL * fb.size
    assert tr.max_gap <= POSE_TOL * fb.size
    # the assembly sign (circuit of a crank-rocker) never changes
    A = complex(*fb.ground[0]) + fb.crank * np.exp(1j * tr.joint_angles[:, 0])
    B = complex(*fb.ground[1]) + fb.follower * np.exp(1j * tr.joint_angles[:, 2])
    assert np.all(sigma_of(fb, A, B) == sigma)


@pytest.mark.parametrize("unit", [1e3, 1e-4, 1e-5, 1e6])
def test_accuracy_does_not_depend_on_the_length_unit(unit):
    """Millimetres, and linkages micrometres long in metres (whose links MuJoCo would
    refuse with the size-scaled density alone: inertia under mjMINVAL) or kilometres long."""
    fb = CRANK_ROCKER
    scaled = FourBar(ground=np.asarray(fb.ground) * unit, coupler=np.asarray(fb.coupler) * unit,
                     crank=fb.crank * unit, follower=fb.follower * unit)
    tr = simulate(scaled, 0.7, 1.0, steps=1000)
    assert tr.warnings == {}
    assert _pin_error(scaled, tr, 1.0) <= POSE_TOL * scaled.size


@pytest.mark.parametrize("sigma", [1.0, -1.0])
def test_non_grashof_sweep_stays_on_its_branch_between_the_stops(sigma):
    fb = TRIPLE_ROCKER
    lo_, = loops(fb)
    dead = sorted(lo_.dead_points)
    assert dead[1] == pytest.approx(math.radians(127.17), abs=1e-4)  # the notes' analytic limit
    tr = simulate(fb, 0.3, sigma)
    assert tr.warnings == {}
    lo, hi, _ = crank_stops(fb, 0.3)
    assert dead[0] < lo < hi < dead[1]
    # it gets to both stops (within the drive's lag), never beyond
    assert tr.crank_angle.max() == pytest.approx(hi, abs=1e-3)
    assert tr.crank_angle.min() == pytest.approx(lo, abs=1e-3)
    assert tr.crank_angle.max() < dead[1] and tr.crank_angle.min() > dead[0]
    # the branch: σ from the simulated pins never changes
    A = complex(*fb.ground[0]) + fb.crank * np.exp(1j * tr.joint_angles[:, 0])
    B = complex(*fb.ground[1]) + fb.follower * np.exp(1j * tr.joint_angles[:, 2])
    assert np.all(sigma_of(fb, A, B) == sigma)
    assert _pin_error(fb, tr, sigma) <= 10 * POSE_TOL * fb.size  # near the dead points, still close


def test_the_stops_sit_at_the_named_folding_distance():
    fb = TRIPLE_ROCKER
    lo, hi, _ = crank_stops(fb, 0.0)
    e = np.abs(fb.crank * np.exp(1j * np.array([lo, hi])) - complex(*fb.ground[1]))
    h, r2 = fb.coupler_length, fb.follower
    fold = np.minimum(e - abs(h - r2), h + r2 - e)
    np.testing.assert_allclose(fold, DEAD_POINT_STOP * fb.size, rtol=1e-9)


def test_waypoints_full_turn_and_rocking():
    np.testing.assert_allclose(sweep_waypoints(CRANK_ROCKER, 0.7), [0.7, 0.7 + 2 * math.pi])
    w = sweep_waypoints(TRIPLE_ROCKER, 0.3)
    lo, hi, _ = crank_stops(TRIPLE_ROCKER, 0.3)
    np.testing.assert_allclose(w, [0.3, hi, lo, 0.3])


def test_profile_is_smooth_and_never_steps():
    tau = np.linspace(0, 1, 20001)
    s = _profile(tau)
    assert s[0] == 0 and s[-1] == pytest.approx(1, abs=1e-15)
    v = np.gradient(s, tau)
    acc = np.gradient(v, tau)
    assert np.all(np.diff(s) >= 0)
    assert v[0] == pytest.approx(0, abs=1e-3) and v[-1] == pytest.approx(0, abs=1e-3)
    assert np.max(np.abs(np.diff(acc))) < 0.1  # continuous acceleration: no jumps between samples
    # a command over waypoints: bounded step-to-step change (no setpoint step)
    t, th = command(np.array([0.0, 2.0, -1.0, 0.0]), 1000, 0.002)
    assert th[0] == 0 and th[-1] == pytest.approx(0, abs=1e-12)
    peak = 6.0 / (1000 * 0.002) / (1 - 0.15)  # mean speed / (1 − ramp) for a trapezoid
    assert np.max(np.abs(np.diff(th))) <= peak * 0.002 * 1.001


def test_positions_are_read_after_kinematics_and_shapes():
    tr = simulate(CRANK_ROCKER, 0.7, 1.0, steps=50)
    assert tr.body_pos.shape == (51, 3, 3) and tr.body_quat.shape == (51, 3, 4)
    assert tr.joint_angles.shape == (51, 3) and tr.coupler_pose.shape == (51, 3)
    np.testing.assert_allclose(tr.body_pos[:, 0, :2], np.tile(CRANK_ROCKER.ground[0], (51, 1)), atol=1e-15)
    # the stored pose of each row is the pose of that row's crank angle, not of the previous step's
    # (a stale read would be off by a whole step's motion)
    cfg = configuration(CRANK_ROCKER, tr.crank_angle, 1.0)
    per_step = np.max(np.abs(np.diff(tr.coupler_pose[:, :2], axis=0)))
    assert np.max(np.abs(tr.coupler_pose[:, :2] - cfg.pose[:, :2])) < 0.01 * per_step
    np.testing.assert_allclose(np.linalg.norm(tr.body_quat, axis=-1), 1.0, atol=1e-12)


def test_warnings_are_collected_not_printed(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    # commanded far past the dead point, a drive as stiff as the loop tears it (notes §4)
    tr = simulate(TRIPLE_ROCKER, 0.3, 1.0, steps=600, waypoints=[0.3, math.radians(170.0)])
    torn = tr.max_gap > 1e-3 * TRIPLE_ROCKER.size
    assert torn or tr.warnings
    out = capfd.readouterr()
    assert "WARNING" not in out.out + out.err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_integrator_override_and_bad_name():
    tr = simulate(CRANK_ROCKER, 0.7, 1.0, steps=100, integrator="implicitfast")
    assert tr.info["integrator"] == "mjINT_IMPLICITFAST"
    with pytest.raises(InputError, match="integrator"):
        simulate(CRANK_ROCKER, 0.7, 1.0, steps=10, integrator="leapfrog")


def test_a_model_assembled_elsewhere_is_refused_rather_than_stepped():
    from pipeline.mjcf import build_mjcf

    with pytest.raises(InputError, match="xml"):
        simulate(CRANK_ROCKER, 0.7, 1.0, steps=10, xml=build_mjcf(CRANK_ROCKER, 1.2, 1.0))


def _fold(fb: FourBar, phi) -> np.ndarray:
    """Folding distance min(e − |h − ρ2|, h + ρ2 − e), e = |A(φ) − B0|, computed here."""
    A = complex(*fb.ground[0]) + fb.crank * np.exp(1j * np.asarray(phi, dtype=float))
    e = np.abs(A - complex(*fb.ground[1]))
    h, r2 = fb.coupler_length, fb.follower
    return np.minimum(e - abs(h - r2), h + r2 - e)


#: A parallelogram (folds on the ground line, twice a turn), a kite (once) and a crank-rocker (never).
PARALLELOGRAM = FourBar(np.array([[0.0, 0.0], [3.0, 0.0]]), np.array([[0.0, 0.0], [3.0, 0.0]]), 1.0, 1.0)
KITE = FourBar(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 0.0], [3.0, 0.0]]), 1.0, 3.0)


@pytest.mark.parametrize("fb, phi0", [(PARALLELOGRAM, 1.0), (PARALLELOGRAM, -2.0), (PARALLELOGRAM, 7.5),
                                      (KITE, 2.0), (KITE, -3.0)])
def test_a_full_turn_past_a_fold_stops_short_of_it(fb, phi0):
    """A crank that turns fully through a change point is swept between the stops short of its folds
    (MuJoCo's soft loop may take either circuit through one): the stops hold φ0, sit at the named
    folding distance, and every angle between them keeps at least that much."""
    assert loops(fb)[0].kind == "full"
    lo, hi, start = crank_stops(fb, phi0)
    assert start == phi0 and lo < phi0 < hi
    dist = DEAD_POINT_STOP * fb.size
    np.testing.assert_allclose(_fold(fb, [lo, hi]), dist, rtol=1e-9)
    inside = np.linspace(lo, hi, 20001)
    assert np.min(_fold(fb, inside)) >= dist * (1 - 1e-9)
    # just outside, the fold is nearer: the interval is the largest such
    assert np.all(_fold(fb, [lo - 1e-3, hi + 1e-3]) < dist)
    w = sweep_waypoints(fb, phi0)
    np.testing.assert_allclose(w, [phi0, hi, lo, phi0])


def test_a_full_turn_clear_of_any_fold_has_no_stops():
    assert crank_stops(CRANK_ROCKER, 0.7) is None
    assert np.min(_fold(CRANK_ROCKER, np.linspace(0, 2 * np.pi, 10001))) > DEAD_POINT_STOP * CRANK_ROCKER.size
