"""Crank torque and pin loads from MuJoCo (pipeline.dynamics), checked against independent models.

The truth here is computed in this file, not by the package: the closed-form position solution
(:func:`pipeline.fourbar.configuration`) differentiated numerically (5-point central differences) gives
the velocities and accelerations; the masses come from the bar formula written out again. Then

* virtual work: ``τ ω = dT/dt − P_gravity``, ``dT/dt`` by differentiating the kinetic energy ``T(φ)``;
* hand statics of the massless linkage (the follower a two-force member) for a slow crank;
* Newton–Euler for the three moving links: a 9 × 9 linear system per instant for the four pin forces
  and the torque.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.closest import closest_poses
from pipeline.dynamics import (
    CSV_COLUMNS,
    MEASURED_KEYS,
    PINS,
    PREROLL_STEPS,
    VIRTUAL_WORK_TOL,
    mass_model,
    simulate_dynamics,
    virtual_work_torque,
)
from pipeline.errors import InputError
from pipeline.fourbar import FourBar, configuration
from pipeline.mjcf import build_mjcf, compile_model
from pipeline.task import task_from_json

TASKS = Path(__file__).resolve().parent.parent / "pipeline" / "tasks"

#: MuJoCo's torque and the virtual-work torque agree at every step within this fraction of the peak.
TORQUE_TOL = 0.01
#: Pin forces against Newton–Euler, as a fraction of the largest pin load of the sweep.
PIN_TOL = 0.01
#: The slow crank against hand statics of the massless linkage, as a fraction of the peak torque.
STATIC_TOL = 0.01
#: Finite-difference steps (rad) for velocities and for dT/dφ.
H_VEL, H_ENERGY = 1e-4, 1e-3

#: A crank-rocker in metres (the notes' a=.1, b=.35, c=.3, d=.3 with an offset coupler frame).
CRANK_ROCKER = FourBar.from_json({"ground": [[0.0, 0.0], [0.3, 0.0]],
                                  "coupler": [[0.02, -0.01], [0.36, 0.05]], "crank": 0.1, "follower": 0.3})


# --- the independent model ----------------------------------------------------------------------------
def d1(f, x, h):
    return (8.0 * (f(x + h) - f(x - h)) - (f(x + 2 * h) - f(x - 2 * h))) / (12.0 * h)


def d2(f, x, h):
    return (-f(x + 2 * h) + 16.0 * f(x + h) - 30.0 * f(x) + 16.0 * f(x - h) - f(x - 2 * h)) / (12.0 * h * h)


class Truth:
    """Rigid-body model of the four-bar from the closed-form positions (SI units)."""

    def __init__(self, fb: FourBar, spec, sigma: float):
        s = spec.metres
        self.fb = FourBar(np.asarray(fb.ground) * s, np.asarray(fb.coupler) * s, fb.crank * s,
                          fb.follower * s)
        self.sigma = sigma
        w, t = spec.section
        mass = lambda L: spec.density * w * t * L  # noqa: E731
        bar_i = lambda m, L: m * (L * L + w * w) / 12.0  # noqa: E731
        f = self.fb
        a, b = (complex(*p) for p in f.coupler)
        h = abs(b - a)
        mc, mp = mass(h), spec.payload_mass
        cp = complex(*spec.payload_center) * s
        cc = (mc * 0.5 * (a + b) + mp * cp) / (mc + mp)
        self.m = np.array([mass(f.crank), mc + mp, mass(f.follower)])
        self.i = np.array([bar_i(self.m[0], f.crank),
                           bar_i(mc, h) + mc * abs(0.5 * (a + b) - cc) ** 2 + spec.payload_inertia
                           + mp * abs(cp - cc) ** 2,
                           bar_i(self.m[2], f.follower)])
        self.c_coupler = cc  # in the coupler frame
        self.g = complex(*(spec.gravity or (0.0, 0.0)))

    def state(self, phi):
        """World positions: pins A, B and the three centres of mass; link angles (crank, coupler,
        follower)."""
        f = self.fb
        cfg = configuration(f, np.asarray(phi, dtype=float), self.sigma)
        A0, B0 = complex(*f.ground[0]), complex(*f.ground[1])
        th = cfg.pose[..., 2]
        t = cfg.pose[..., 0] + 1j * cfg.pose[..., 1]
        psi = np.unwrap(np.atleast_1d(np.angle(cfg.B - B0))).reshape(np.shape(phi))
        com = np.stack([A0 + 0.5 * (cfg.A - A0), t + np.exp(1j * th) * self.c_coupler,
                        B0 + 0.5 * (cfg.B - B0)], axis=-1)
        ang = np.stack([np.asarray(phi, dtype=float), np.unwrap(np.atleast_1d(th)).reshape(np.shape(phi)),
                        psi], axis=-1)
        return cfg.A, cfg.B, com, ang

    def _pos(self, phi):
        A, B, com, ang = self.state(phi)
        return np.concatenate([com, ang.astype(complex)], axis=-1)

    def rates(self, phi, omega):
        """Per link: centre velocity (complex) and angular rate, by d/dt = ω d/dφ."""
        v = d1(self._pos, phi, H_VEL) * omega
        return v[..., :3], v[..., 3:].real

    def accels(self, phi, omega):
        a = d2(self._pos, phi, H_ENERGY) * omega**2
        return a[..., :3], a[..., 3:].real

    def kinetic(self, phi, omega):
        v, w = self.rates(phi, omega)
        return 0.5 * np.sum(self.m * np.abs(v) ** 2 + self.i * w**2, axis=-1)

    def virtual_work(self, phi, omega):
        """τ (counter-clockwise) from τ ω = dT/dt − P_gravity."""
        dT = d1(lambda x: self.kinetic(x, omega), phi, H_ENERGY) * omega
        v, _ = self.rates(phi, omega)
        pg = np.sum(self.m * np.real(np.conj(self.g) * v), axis=-1)
        return (dT - pg) / omega

    def newton_euler(self, phi, omega):
        """Pin forces (on the outer link: ground→crank at A0, crank→coupler at A, follower→coupler at
        B, ground→follower at B0) ``(4, 2)`` and the torque, from the 9 × 9 system at one instant."""
        A, B, com, _ = self.state(phi)
        acc, alpha = self.accels(phi, omega)
        A0, B0 = complex(*self.fb.ground[0]), complex(*self.fb.ground[1])
        c1, c2, c3 = com

        def r(p, c):  # torque of a unit force (x, y) at p about c: cross(p − c, F)
            d = p - c
            return [-d.imag, d.real]

        M = np.zeros((9, 9))
        rhs = np.zeros(9)
        # unknowns: F_A0 (0, 1), F_A (2, 3), F_B (4, 5), F_B0 (6, 7), τ (8)
        M[0:2, 0:2], M[0:2, 2:4] = np.eye(2), -np.eye(2)
        M[2, 0:2], M[2, 2:4], M[2, 8] = r(A0, c1), [-x for x in r(A, c1)], 1.0
        M[3:5, 2:4], M[3:5, 4:6] = np.eye(2), np.eye(2)
        M[5, 2:4], M[5, 4:6] = r(A, c2), r(B, c2)
        M[6:8, 6:8], M[6:8, 4:6] = np.eye(2), -np.eye(2)
        M[8, 6:8], M[8, 4:6] = r(B0, c3), [-x for x in r(B, c3)]
        for k, (rows, rot) in enumerate(((slice(0, 2), 2), (slice(3, 5), 5), (slice(6, 8), 8))):
            lin = self.m[k] * (acc[k] - self.g)
            rhs[rows] = [lin.real, lin.imag]
            rhs[rot] = self.i[k] * alpha[k]
        x = np.linalg.solve(M, rhs)
        return x[:8].reshape(4, 2), x[8]


#: A run's four-bar for the thesis' poses 0–4 in a drivable arc of transmission ≥ 20° (from `fourbar run`
#: with 4 starts): its working range starts 2° after the crank's dead-point stop, room for 39 lead-in
#: steps of a 2000-step sweep.
HSIEH_ARC = FourBar.from_json({"ground": [[6.699557356012588, 6.3260553503982155],
                                          [1.8694834982918793, 11.513976841890086]],
                               "coupler": [[-1.8717309817283487, -3.7312313388304283],
                                           [-5.130537240249741, -9.232075554933491]],
                               "crank": 9.371686977728816, "follower": 6.665253263732013})
#: A run's four-bar (metres, coupler 23 m long) for ``UNSTABLE_TASK``, which MuJoCo cannot integrate at
#: 100,000 rpm (BADQACC at the first step).
UNSTABLE = FourBar.from_json({"ground": [[8.802889576556685, 23.544691978526885],
                                         [3.9418397748878338, 3.338745971362103]],
                              "coupler": [[14.535789931913131, 21.11590542784306],
                                          [4.293088932567392, 0.5747368357054062]],
                              "crank": 4.393947220981211, "follower": 2.5303143286172327})
UNSTABLE_TASK = {"poses": [[0, 0, 0], [1, 0, 0.1], [2, 1, 0.2], [3, 1, 0.4], [2, 3, 0.5]], "units": "m",
                 "dynamics": {"rpm": 100000}}


def _task(fb: FourBar, phis, *, units="m", ordered=True, sigma=1.0, **dynamics):
    poses = configuration(fb, np.asarray(phis, dtype=float), sigma).pose
    return task_from_json({"poses": poses.tolist(), "units": units, "ordered": ordered,
                           "dynamics": dynamics})


def _hsieh(**dynamics):
    obj = json.loads((TASKS / "hsieh2017-9.json").read_text())
    obj["units"] = "mm"
    obj["dynamics"] = dynamics
    task = task_from_json(obj)
    return task, task.published_solution


def _hsieh_arc_task():
    obj = json.loads((TASKS / "hsieh2017-9.json").read_text())
    return task_from_json({"poses": obj["poses"][:5], "angle_unit": obj["angle_unit"], "ordered": True,
                           "units": "mm", "penalties": {"transmission": {"min_deg": 20}}, "dynamics": {}})


def _sweep_as_run(fb, task):
    """The dynamics sweep as `fourbar run` does it: the closest poses on the drivable arc."""
    from pipeline.drivable import arc_closest
    from pipeline.penalties import default_settings
    from pipeline.runner import dynamics_sweep

    mu_min = default_settings(task.penalties).transmission_bound
    on_arc = arc_closest(fb, task.poses, task.metric, mu_min, task.ordered, driver="A0")
    assert on_arc is not None
    return dynamics_sweep(fb, task.dynamics, on_arc.on_circuits(), mu_min, task.ordered)


def _run(fb, task):
    cp = closest_poses(fb, task.poses, task.metric)
    dyn = simulate_dynamics(fb, task.dynamics, cp, ordered=task.ordered)
    assert dyn is not None and dyn.status == "ok", dyn and dyn.reason
    return dyn


# --- MuJoCo against virtual work ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def crank_rocker_cw():
    """An ordered task met clockwise: payload off the coupler origin, gravity on, 90 rpm."""
    task = _task(CRANK_ROCKER, [5.6, 4.4, 2.9, 1.4, 0.3], rpm=90,
                 payload={"mass": 1.5, "center": [0.12, 0.06], "inertia": 0.002}, section=[0.03, 0.01])
    return task, _run(CRANK_ROCKER, task)


@pytest.fixture(scope="module")
def hsieh():
    task, fb = _hsieh(rpm=45, payload={"mass": 1.0, "center": [2.0, -1.5], "inertia": 0.001})
    return task, fb, _run(fb, task)


def test_torque_matches_virtual_work_at_every_step_full_turn(crank_rocker_cw):
    task, dyn = crank_rocker_cw
    assert dyn.range.full and dyn.range.direction == -1
    assert np.all(dyn.crank_speed < 0)  # clockwise, signed counter-clockwise positive
    assert dyn.crank_speed == pytest.approx(-90 * 2 * math.pi / 60, rel=1e-4)
    # a whole turn, to the rounding of the timestep to whole nanoseconds
    assert abs(dyn.crank_angle[-1] - dyn.crank_angle[0]) == pytest.approx(2 * math.pi, rel=1e-5)
    truth = Truth(CRANK_ROCKER, task.dynamics, dyn.range.sigma)
    tau_vw = truth.virtual_work(dyn.crank_angle, dyn.omega) * dyn.range.direction
    peak = np.max(np.abs(dyn.torque))
    assert np.max(np.abs(dyn.torque - tau_vw)) <= TORQUE_TOL * peak
    # power = torque × |speed| with the reported sign: the mean power over a turn is zero (conservative)
    assert dyn.power == pytest.approx(dyn.torque * np.abs(dyn.crank_speed), rel=1e-12, abs=1e-12)
    assert abs(np.trapezoid(dyn.power, dyn.time)) <= 0.01 * np.max(np.abs(dyn.power)) * dyn.time[-1]


def test_torque_matches_virtual_work_rocking_crank_in_millimetres(hsieh):
    task, fb, dyn = hsieh
    assert not dyn.range.full and dyn.lead_in == PREROLL_STEPS
    truth = Truth(fb, task.dynamics, dyn.range.sigma)
    tau_vw = truth.virtual_work(dyn.crank_angle, dyn.omega) * dyn.range.direction
    assert np.max(np.abs(dyn.torque - tau_vw)) <= TORQUE_TOL * np.max(np.abs(dyn.torque))
    # the package's own analytic check agrees with this one to rounding
    own = virtual_work_torque(mass_model(fb, task.dynamics), dyn.crank_angle, dyn.range.sigma, dyn.omega)
    assert own * dyn.range.direction == pytest.approx(tau_vw, abs=1e-6 * np.max(np.abs(tau_vw)))


def test_ordered_rocking_range_runs_from_first_to_last_target_on_their_branch(hsieh):
    task, fb, dyn = hsieh
    cp = closest_poses(fb, task.poses, task.metric)
    on = dyn.range.targets
    assert on == [1, 2, 3, 4, 5, 6, 7]  # the thesis' linkage has targets 0 and 8 on the other branch
    first, last = (math.remainder(dyn.crank_angle[i] - cp.crank_angle[j], 2 * math.pi)
                   for i, j in ((0, on[0]), (-1, on[-1])))
    assert abs(first) < 1e-6 and abs(last) < 1e-3
    # the crank meets targets 1…7 in order: the crank angles of the closest poses are monotone along it
    u = np.unwrap(cp.crank_angle[on]) * dyn.range.direction
    assert np.all(np.diff(u) > 0)


def test_unordered_task_turns_counter_clockwise_over_the_span_of_its_closest_poses():
    from pipeline.dynamics import working_range

    task, fb = _hsieh()
    poses = task.poses[::-1]  # the thesis' targets in reverse: met clockwise
    cp = closest_poses(fb, poses, task.metric)
    ordered = working_range(fb, cp, True)
    free = working_range(fb, cp, False)
    assert ordered is not None and free is not None
    assert ordered.direction == -1 and free.direction == 1
    assert free.start == pytest.approx(ordered.end) and free.end == pytest.approx(ordered.start)
    forward = working_range(fb, closest_poses(fb, task.poses, task.metric), True)
    assert forward is not None and forward.direction == 1


def test_a_given_working_range_is_driven_as_given():
    from pipeline.dynamics import WorkingRange

    task = _task(CRANK_ROCKER, [0.3, 1.4, 2.9, 4.4, 5.6], rpm=30)
    cp = closest_poses(CRANK_ROCKER, task.poses, task.metric)
    given = WorkingRange(2.0, 0.5, 1.0, -1, False, [1], "a piece of the turn, clockwise")
    dyn = simulate_dynamics(CRANK_ROCKER, task.dynamics, cp, working=given)
    assert dyn is not None and dyn.status == "ok" and dyn.range == given
    assert dyn.lead_in == PREROLL_STEPS  # the crank turns fully: nothing stops the lead-in
    assert dyn.crank_angle[0] == pytest.approx(2.0, abs=1e-6)
    assert dyn.crank_angle[-1] == pytest.approx(0.5, abs=1e-4) and np.all(dyn.crank_speed < 0)
    truth = Truth(CRANK_ROCKER, task.dynamics, 1.0)
    tau_vw = truth.virtual_work(dyn.crank_angle, dyn.omega) * -1
    assert np.max(np.abs(dyn.torque - tau_vw)) <= TORQUE_TOL * np.max(np.abs(dyn.torque))


def test_pin_forces_match_newton_euler(crank_rocker_cw, hsieh):
    for task, fb, dyn in ((*crank_rocker_cw[:1], CRANK_ROCKER, crank_rocker_cw[1]), hsieh):
        truth = Truth(fb, task.dynamics, dyn.range.sigma)
        scale = np.max(dyn.pin_loads)
        for k in range(0, dyn.steps, 97):
            forces, tau = truth.newton_euler(dyn.crank_angle[k], dyn.omega)
            assert np.max(np.abs(dyn.pin_forces[k] - forces)) <= PIN_TOL * scale, (k, forces)
            tol = TORQUE_TOL * np.max(np.abs(dyn.torque))
            assert tau * dyn.range.direction == pytest.approx(dyn.torque[k], abs=tol)


def test_slow_crank_with_massless_links_matches_hand_statics():
    """Payload weight only: the follower is a two-force member, the coupler balances three forces.
    (Links of 1 kg/m³ weigh 1e-5 of the payload; much lighter ones tear MuJoCo's soft loop, which the
    result reports as a failed status: see the next test.)"""
    task = _task(CRANK_ROCKER, [0.3, 1.4, 2.9, 4.4, 5.6], rpm=2, density=1.0,
                 payload={"mass": 2.0, "center": [0.15, 0.08], "inertia": 0.0}, gravity=[0.0, -9.81])
    dyn = _run(CRANK_ROCKER, task)
    fb = mass_model(CRANK_ROCKER, task.dynamics).fourbar  # metres
    cfg = configuration(fb, dyn.crank_angle, dyn.range.sigma)
    A0, B0 = complex(*fb.ground[0]), complex(*fb.ground[1])
    P = cfg.pose[:, 0] + 1j * cfg.pose[:, 1] + np.exp(1j * cfg.pose[:, 2]) * complex(0.15, 0.08)
    W = 2.0 * complex(0.0, -9.81)
    u = (cfg.B - B0) / np.abs(cfg.B - B0)
    cross = lambda p, q: np.imag(np.conj(p) * q)  # noqa: E731
    f = -cross(P - cfg.A, W) / cross(cfg.B - cfg.A, u)  # follower force on the coupler, along u
    F_A = -W - f * u  # crank on coupler
    tau = cross(cfg.A - A0, F_A) * dyn.range.direction
    peak = np.max(np.abs(tau))
    assert np.max(np.abs(dyn.torque - tau)) <= STATIC_TOL * peak
    loads = dyn.pin_loads
    assert np.max(np.abs(loads[:, PINS.index("A")] - np.abs(F_A))) <= STATIC_TOL * np.max(np.abs(F_A))
    assert np.max(np.abs(loads[:, PINS.index("B")] - np.abs(f))) <= STATIC_TOL * np.max(np.abs(F_A))


def test_links_too_light_for_the_soft_loop_are_a_failed_status_not_a_result():
    task = _task(CRANK_ROCKER, [0.3, 1.4, 2.9, 4.4, 5.6], rpm=2, density=1e-3,
                 payload={"mass": 2.0, "center": [0.15, 0.08], "inertia": 0.0})
    cp = closest_poses(CRANK_ROCKER, task.poses, task.metric)
    dyn = simulate_dynamics(CRANK_ROCKER, task.dynamics, cp, ordered=True)
    assert dyn is not None and dyn.status == "failed" and "loop gap" in dyn.reason
    _assert_no_numbers(dyn.to_json())


def _assert_no_numbers(j):
    """A failed sweep's report object: status, reason and the setting, every measured number null."""
    def numbers(x):
        if isinstance(x, dict):
            return [v for y in x.values() for v in numbers(y)]
        return [x] if isinstance(x, (int, float)) and not isinstance(x, bool) else []

    json.dumps(j, allow_nan=False)
    assert j["status"] == "failed" and j["reason"]
    assert set(MEASURED_KEYS) <= set(j)
    assert numbers({k: v for k, v in j.items() if k in MEASURED_KEYS and k != "health"}) == []
    assert j["health"]["max_gap_m"] is None and j["health"]["speed_drift_rad_s"] is None
    assert j["pin_peak_N"] == {p: None for p in PINS}
    # the setting stays: what was asked for and the masses used
    assert j["rpm"] > 0 and j["steps"] > 0 and j["links"]["coupler"]["mass_kg"] > 0


def test_an_unstable_sweep_reports_its_failure_not_its_junk():
    task = task_from_json(UNSTABLE_TASK)
    dyn = _sweep_as_run(UNSTABLE, task)
    assert dyn is not None and dyn.status == "failed" and "BADQACC" in dyn.reason
    j = dyn.to_json()
    _assert_no_numbers(j)
    assert j["health"]["warnings"] == {"BADQACC": 1}  # the diagnosis stays


def test_a_range_that_starts_near_a_dead_point_stop_agrees_with_virtual_work_at_every_step():
    """The thesis' poses 0–4 in a 20° drivable arc: 39 lead-in steps of 2000 left MuJoCo's start
    transient in the data (60 % of the peak off virtual work at the first step, the peak 26 % low)
    under the status ok; the sweep is refined until it agrees (8000 steps)."""
    task = _hsieh_arc_task()
    dyn = _sweep_as_run(HSIEH_ARC, task)
    assert dyn is not None and dyn.status == "ok", dyn.reason
    assert not dyn.range.full and dyn.lead_in == PREROLL_STEPS and dyn.steps > 2001
    truth = Truth(HSIEH_ARC, task.dynamics, dyn.range.sigma)
    tau_vw = truth.virtual_work(dyn.crank_angle, dyn.omega) * dyn.range.direction
    peak = np.max(np.abs(tau_vw))
    assert np.max(np.abs(dyn.torque - tau_vw)) <= TORQUE_TOL * peak
    j = dyn.to_json()
    assert abs(j["torque_peak_Nm"]) == pytest.approx(peak, rel=TORQUE_TOL)
    assert j["virtual_work"]["max_error_over_peak"] <= VIRTUAL_WORK_TOL
    assert "refined from 2000 steps" in j["reason"]


def test_a_sweep_off_virtual_work_is_failed(monkeypatch):
    """Without refinements the same sweep misses the bound: failed, its reason saying by how much."""
    import pipeline.dynamics as dynamics

    monkeypatch.setattr(dynamics, "MAX_REFINEMENTS", 0)
    dyn = _sweep_as_run(HSIEH_ARC, _hsieh_arc_task())
    assert dyn is not None and dyn.status == "failed"
    assert "off the virtual-work torque" in dyn.reason and "even at 2000 steps" in dyn.reason
    _assert_no_numbers(dyn.to_json())


def test_a_run_whose_dynamics_failed_is_inconclusive_without_junk_files(tmp_path):
    from pipeline.recording import TOPIC_DYNAMICS
    from pipeline.runner import execute

    task_path = tmp_path / "task.json"
    task_path.write_text(json.dumps(UNSTABLE_TASK))
    outcome = execute(str(task_path), out=tmp_path / "runs", starts=4)  # as `fourbar run --starts 4`
    rep, run = outcome.report, Path(outcome.run_dir)
    assert rep["dynamics"]["status"] == "failed", rep["fourbar"]
    _assert_no_numbers(rep["dynamics"])
    assert rep["status"] == "inconclusive" and rep["exit_code"] == 1
    assert any(r.startswith("dynamics failed: ") for r in rep["reasons"])
    # no files from junk numbers; the model is written (it is what to open to see why)
    assert not (run / "dynamics.csv").exists() and not (run / "torque.png").exists()
    assert rep["files"]["mjcf_dynamics"] == "dynamics.xml" and (run / "dynamics.xml").stat().st_size
    assert "dynamics_csv" not in rep["files"] and "figure_torque" not in rep["files"]
    compile_model((run / "dynamics.xml").read_text())
    from mcap.reader import make_reader

    with open(run / "motion.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    assert TOPIC_DYNAMICS not in {c.topic for c in summary.channels.values()}


# --- masses, model, outputs -------------------------------------------------------------------------------
def test_compiled_model_carries_the_masses_and_gravity(crank_rocker_cw):
    task, dyn = crank_rocker_cw
    m = compile_model(dyn.mjcf)
    truth = Truth(CRANK_ROCKER, task.dynamics, 1.0)
    for k, name in enumerate(("crank", "coupler", "follower")):
        assert m.body(name).mass[0] == pytest.approx(truth.m[k], rel=1e-12)
        # the largest principal moment of a flat body is the one about z
        assert max(m.body(name).inertia) == pytest.approx(truth.i[k], rel=1e-9)
    assert m.opt.gravity.tolist() == [0.0, -9.81, 0.0]
    # the coupler's centre of mass, in its body frame (the task's coupler frame)
    assert m.body("coupler").ipos[:2] == pytest.approx([truth.c_coupler.real, truth.c_coupler.imag])


def test_without_dynamics_the_model_is_unchanged():
    xml = build_mjcf(CRANK_ROCKER, 0.7, 1.0)
    assert "inertial" not in xml and "motor" not in xml and 'gravity="0 0 0"' in xml
    assert xml == build_mjcf(CRANK_ROCKER, 0.7, 1.0, inertials=None, gravity=None)


def test_report_object_and_csv(crank_rocker_cw, tmp_path):
    _task_, dyn = crank_rocker_cw
    j = dyn.to_json()
    json.dumps(j, allow_nan=False)
    assert j["status"] == "ok" and j["direction"] == "clockwise"
    k = int(np.argmax(np.abs(dyn.torque)))
    assert j["torque_peak_Nm"] == dyn.torque[k]
    assert j["torque_rms_Nm"] == pytest.approx(np.sqrt(np.mean(dyn.torque**2)))
    assert j["virtual_work"]["max_error_over_peak"] <= TORQUE_TOL
    assert set(j["pin_peak_N"]) == set(PINS)
    assert j["links"]["coupler"]["payload_mass_kg"] == 1.5
    path = tmp_path / "dynamics.csv"
    dyn.write_csv(path)
    rows = path.read_text().splitlines()
    assert rows[0] == ",".join(CSV_COLUMNS) and len(rows) == dyn.steps + 1
    first = [float(x) for x in rows[1].split(",")]
    assert first[1] == pytest.approx(math.degrees(math.remainder(dyn.crank_angle[0], 2 * math.pi)))
    assert first[2] < 0 and first[5] == pytest.approx(dyn.pin_loads[0, 0])


# --- the task block -----------------------------------------------------------------------------------------
def _with(dynamics, units="mm"):
    obj = {"poses": [[0, 0, 0], [1, 0.5, 0.3], [2, 0.8, 0.6]], "dynamics": dynamics}
    if units is not None:
        obj["units"] = units
    return obj


@pytest.mark.parametrize("dynamics, units, field", [
    ({"payload": {"mass": -1}}, "mm", "dynamics.payload.mass"),
    ({"payload": {"inertia": -0.1}}, "mm", "dynamics.payload.inertia"),
    ({"density": 0}, "mm", "dynamics.density"),
    ({"rpm": -60}, "mm", "dynamics.rpm"),
    ({"rpm": float("inf")}, "mm", "dynamics.rpm"),
    ({"rpm": "60"}, "mm", "dynamics.rpm"),
    ({"section": [0.02]}, "mm", "dynamics.section"),
    ({"section": [0.02, -0.005]}, "mm", "dynamics.section"),
    ({"gravity": [0, -9.81, 0]}, "mm", "dynamics.gravity"),
    ({"gravity": [0, float("nan")]}, "mm", "dynamics.gravity"),
    ({"payload": {"center": [0, True]}}, "mm", "dynamics.payload.center"),
    ({"payload": []}, "mm", "dynamics.payload"),
    ({"speed": 3}, "mm", "dynamics.speed"),
    ([60], "mm", "dynamics"),
    ({}, "furlong", "units"),
    ({}, None, "units"),
])
def test_bad_dynamics_block_names_the_field(dynamics, units, field):
    with pytest.raises(InputError) as e:
        task_from_json(_with(dynamics, units))
    assert e.value.field == field


def test_block_defaults_units_and_round_trip():
    t = task_from_json(_with({"rpm": 30, "gravity": None}, "in"))
    d = t.dynamics
    assert (d.rpm, d.density, d.section, d.payload_mass, d.gravity, d.metres) == (
        30.0, 2700.0, (0.02, 0.005), 1.0, None, 0.0254)
    again = task_from_json(t.to_json())
    assert again.dynamics == d and again.to_json()["dynamics"]["gravity"] is None
    # without a dynamics block `units` stays free display text
    plain = task_from_json({"poses": _with({})["poses"], "units": "furlong"})
    assert plain.dynamics is None and plain.units == "furlong" and "dynamics" not in plain.to_json()


# --- command line, MCAP, run directory ----------------------------------------------------------------------
def _hsieh_files(tmp_path, **dynamics):
    obj = json.loads((TASKS / "hsieh2017-9.json").read_text())
    obj["units"] = "mm"
    obj["dynamics"] = dynamics
    task_path, fb_path = tmp_path / "task.json", tmp_path / "fb.json"
    task_path.write_text(json.dumps(obj))
    fb_path.write_text(json.dumps(obj["published_solution"]))
    return task_path, fb_path


def test_check_dynamics_json(tmp_path, capsys):
    from pipeline.cli import main

    task_path, fb_path = _hsieh_files(tmp_path, rpm=20, gravity=None)
    main(["check", str(task_path), "--fourbar", str(fb_path), "--dynamics", "--json"])
    out = json.loads(capsys.readouterr().out)
    d = out["dynamics"]
    assert d["status"] == "ok" and d["gravity_m_s2"] == [0.0, 0.0] and d["rpm"] == pytest.approx(20)
    assert d["virtual_work"]["max_error_over_peak"] <= TORQUE_TOL
    # a task without a block and without a known unit: exit 2, one line naming the option
    code = main(["check", "hsieh2017-9", "--fourbar", str(fb_path), "--dynamics"])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and "--dynamics" in err[0] and "units" in err[0]


def test_run_writes_dynamics_outputs_and_the_mcap_channel(tmp_path):
    from mcap.reader import make_reader

    from pipeline.recording import TOPIC_DYNAMICS, load_schema
    from pipeline.runner import execute

    task_path, _ = _hsieh_files(tmp_path, rpm=60)
    outcome = execute(str(task_path), out=tmp_path / "runs", starts=2, seed=0)
    run = Path(outcome.run_dir)
    rep = outcome.report
    d = rep["dynamics"]
    assert list(rep).index("dynamics") == list(rep).index("simulation") + 1
    assert d["status"] == "ok", d["reason"]
    assert d["virtual_work"]["max_error_over_peak"] <= TORQUE_TOL
    for role, name in (("dynamics_csv", "dynamics.csv"), ("figure_torque", "torque.png"),
                       ("mjcf_dynamics", "dynamics.xml")):
        assert rep["files"][role] == name and (run / name).stat().st_size > 0
    rows = (run / "dynamics.csv").read_text().splitlines()
    assert rows[0] == ",".join(CSV_COLUMNS) and len(rows) == d["steps"] + 1
    # the model opened alone starts at the simulated speeds (keyframe qvel) and turns the crank
    import mujoco

    model = compile_model((run / "dynamics.xml").read_text())
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("start").id)
    assert data.joint("crank").qvel[0] == data.joint("motor").qvel[0] == d["crank_speed_rad_s"]
    phi0 = float(data.joint("crank").qpos[0])
    n = d["steps"] - 1
    mujoco.mj_step(model, data, nstep=n)
    assert float(data.joint("crank").qpos[0]) - phi0 == pytest.approx(
        d["crank_speed_rad_s"] * n * d["timestep_s"], rel=1e-3)
    with open(run / "motion.mcap", "rb") as fh:
        msgs = [(ch, json.loads(m.data)) for _s, ch, m in make_reader(fh).iter_messages(
            topics=[TOPIC_DYNAMICS])]
    assert len(msgs) == d["steps"]
    assert msgs[0][0].metadata["torque"] == "N·m"
    peak = max(abs(m["torque"]) for _, m in msgs)
    assert peak == pytest.approx(abs(d["torque_peak_Nm"]))
    # in log-time order as written (a streaming reader reads the file front to back), so that every
    # chunk spans a short stretch of time, not the whole log
    from mcap.stream_reader import StreamReader

    with open(run / "motion.mcap", "rb") as fh:
        written = [r.log_time for r in StreamReader(fh).records if type(r).__name__ == "Message"]
    with open(run / "motion.mcap", "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(written) > 2 * d["steps"] and written == sorted(written)
    assert len(chunks) > 2 and all(c.message_end_time - c.message_start_time < written[-1] / 2
                                   for c in chunks)
    # fourbar inspect lists the channel and summarises it from the file alone
    from pipeline.inspection import format_report, inspect_mcap

    rep_mcap, _ = inspect_mcap(run / "motion.mcap")
    assert rep_mcap.intact and TOPIC_DYNAMICS in {c["topic"] for c in rep_mcap.channels}
    assert rep_mcap.dynamics["steps"] == d["steps"]
    assert rep_mcap.dynamics["torque_peak_Nm"] == pytest.approx(d["torque_peak_Nm"])
    assert rep_mcap.dynamics["pin_peak_N"] == pytest.approx(d["pin_peak_N"])
    assert "dynamics:" in format_report(rep_mcap)
    jsonschema = pytest.importorskip("jsonschema")
    schema = load_schema("fourbar.Dynamics")
    for _, m in msgs[::200]:
        jsonschema.validate(m, schema)


def test_refinement_stops_at_its_step_bound(monkeypatch):
    """A sweep is never refined past MAX_REFINED_STEPS (a slow crank's first sweep is long already:
    16 times it took minutes and gigabytes): here a bound below the second sweep leaves one sweep,
    failed."""
    import pipeline.dynamics as dynamics

    calls: list[int] = []
    sweep = dynamics._sweep

    def counted(*args):
        calls.append(args[5])  # (the steps)
        return sweep(*args)

    monkeypatch.setattr(dynamics, "_sweep", counted)
    monkeypatch.setattr(dynamics, "MAX_REFINED_STEPS", 3000)
    dyn = _sweep_as_run(HSIEH_ARC, _hsieh_arc_task())
    assert calls == [2000] and dyn is not None and dyn.status == "failed"
    monkeypatch.setattr(dynamics, "MAX_REFINED_STEPS", 8000)
    calls.clear()
    dyn = _sweep_as_run(HSIEH_ARC, _hsieh_arc_task())
    assert calls[0] == 2000 and max(calls) <= 8000 and dyn.status == "ok"
