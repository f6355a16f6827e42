"""The MJCF generator: every model compiles, loads from its file assembled, and its coupler body IS
the task's coupler frame (checked against the analytic configuration of pipeline.fourbar)."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest
from fourbars import TYPES, random_fourbar

from pipeline.errors import InputError
from pipeline.fourbar import FourBar, Grashof, configuration, loops
from pipeline.mjcf import TEMPLATE, assemble, build_mjcf, loop_gap, write_mjcf

#: The loop must start closed to this fraction of the linkage size (the issue's requirement).
START_GAP = 1e-6
#: Pose agreement with the analytic configuration at the start (rounding only).
START_POSE = 1e-12


def _cases() -> list[tuple[str, FourBar, float, float]]:
    """Random four-bars of every Grashof type, both signs, at a crank angle inside their range."""
    rng = np.random.default_rng(5)
    out = []
    for kind in TYPES:
        for k in range(2):
            fb = random_fourbar(rng, kind)
            lo = loops(fb)[0]
            phi = float(lo.crank(np.array([0.3 + 0.1 * k]))[0][0])
            for sigma in (1.0, -1.0):
                out.append((f"{kind}-{k}-{sigma:+.0f}", fb, phi, sigma))
    # a millimetre-scale linkage and one with the pose reference point far from the pins
    fb = FourBar(ground=[[0, 0], [300, 0]], coupler=[[20, -10], [360, 50]], crank=100, follower=300)
    out.append(("mm", fb, 0.7, 1.0))
    fb = FourBar(ground=[[1, 2], [1.3, 2]], coupler=[[-2, 3], [-1.65, 3.0]], crank=0.1, follower=0.3)
    out.append(("far-origin", fb, -2.0, -1.0))
    return out


CASES = _cases()


def _load(path) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("start").id)
    mujoco.mj_kinematics(m, d)
    return m, d


@pytest.mark.parametrize("name,fb,phi,sigma", CASES, ids=[c[0] for c in CASES])
def test_model_compiles_and_starts_closed_from_the_written_file(tmp_path, name, fb, phi, sigma):
    path = tmp_path / f"{name}.xml"
    write_mjcf(path, build_mjcf(fb, phi, sigma, feature_points=[[0, 0], [0.1, 0], [0, 0.1]]))
    m, d = _load(path)
    assert loop_gap(m, d) <= START_GAP * fb.size
    # qpos0 is itself assembled (bodies drawn in the assembly), and equals the keyframe
    np.testing.assert_allclose(m.qpos0, m.key("start").qpos, atol=0)
    cfg = configuration(fb, phi, sigma)
    body = d.body("coupler")
    theta = 2.0 * math.atan2(body.xquat[3], body.xquat[0])
    assert np.hypot(*(body.xpos[:2] - cfg.pose[:2])) <= START_POSE * max(fb.size, 1.0) * 10
    assert abs(math.remainder(theta - float(cfg.pose[2]), 2 * math.pi)) <= 1e-12
    # the sites sit on the analytic pins; the end effector is the coupler frame origin
    A, B = complex(cfg.A), complex(cfg.B)
    scale = 1e-12 * max(fb.size, np.abs(fb.params).max())
    assert np.hypot(*(d.site("A").xpos[:2] - [A.real, A.imag])) <= scale
    assert np.hypot(*(d.site("B_follower").xpos[:2] - [B.real, B.imag])) <= scale
    np.testing.assert_allclose(d.site("ee").xpos[:2], cfg.pose[:2], atol=scale)
    # the joint values: crank absolute, coupler relative to the crank, follower absolute
    assert d.joint("crank").qpos[0] == pytest.approx(phi, abs=1e-15)
    rel = d.joint("coupler").qpos[0]
    assert math.remainder(rel - (float(cfg.pose[2]) - phi), 2 * math.pi) == pytest.approx(0, abs=1e-12)
    psi = d.joint("follower").qpos[0]
    assert math.remainder(psi - math.atan2(B.imag - fb.ground[1][1], B.real - fb.ground[1][0]),
                          2 * math.pi) == pytest.approx(0, abs=1e-12)


def test_model_structure_names_and_template_settings():
    fb, phi, sigma = CASES[0][1:]
    xml = build_mjcf(fb, phi, sigma)
    m = mujoco.MjModel.from_xml_string(xml)
    assert [m.body(i).name for i in range(1, m.nbody)] == ["crank", "coupler", "follower"]
    assert [m.joint(i).name for i in range(m.njnt)] == ["crank", "coupler", "follower"]
    assert all(m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(m.njnt))
    np.testing.assert_array_equal(m.jnt_axis, np.tile([0.0, 0.0, 1.0], (3, 1)))
    # two chains from the ground: the coupler hangs on the crank, the follower on the world
    assert m.body("coupler").parentid[0] == m.body("crank").id
    assert m.body("follower").parentid[0] == 0
    loop, drive = m.equality("loop"), m.equality("drive")
    assert loop.type[0] == mujoco.mjtEq.mjEQ_CONNECT and m.eq_objtype[loop.id] == mujoco.mjtObj.mjOBJ_SITE
    assert drive.type[0] == mujoco.mjtEq.mjEQ_JOINT
    # solref at least 2 dt (else refsafe clamps it), no collisions
    assert loop.solref[0] >= 2 * m.opt.timestep
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    # the static part comes from the template
    tmpl = ET.parse(TEMPLATE).getroot()
    opt = tmpl.find("option")
    assert m.opt.timestep == float(opt.get("timestep"))
    assert mujoco.mjtIntegrator(m.opt.integrator).name == "mjINT_" + opt.get("integrator").upper()
    assert {"A0", "B0", "A", "A_coupler", "B_coupler", "B_follower", "ee"} <= {
        m.site(i).name for i in range(m.nsite)}


def test_numbers_are_written_at_full_precision():
    fb = FourBar(ground=[[0, 0], [math.pi / 10, 0]], coupler=[[0, 0], [1 / 3, 0.1]], crank=0.1,
                 follower=math.e / 10)
    root = ET.fromstring(build_mjcf(fb, 1 / 7, 1))
    key = root.find("keyframe/key")
    q = [float(v) for v in key.get("qpos").split()]
    asm = assemble(fb, 1 / 7, 1)
    assert q == list(asm.qpos)  # exact round trip, not 6 digits


def test_a_crank_angle_outside_the_range_is_an_input_error():
    tri = FourBar(ground=[[0, 0], [0.3, 0]], coupler=[[0, 0], [0.25, 0]], crank=0.2, follower=0.2)
    assert loops(tri)[0].kind == "rock"  # |φ| ≤ 127.17°
    with pytest.raises(InputError, match="crank_angle"):
        build_mjcf(tri, math.radians(150.0), 1)
    build_mjcf(tri, math.radians(120.0), 1)


def test_build_is_pure():
    fb, phi, sigma = CASES[3][1:]
    assert build_mjcf(fb, phi, sigma) == build_mjcf(fb, phi, sigma)


def test_every_grashof_type_is_covered():
    kinds = {str(c[0]).rsplit("-", 2)[0] for c in CASES}
    assert {str(k) for k in Grashof if k != Grashof.CHANGE_POINT} <= kinds
