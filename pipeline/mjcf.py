"""The MJCF model of a four-bar (SPEC §7): a pure function from a design and its assembly to XML text.

The static part (options, defaults, materials, the drawing plane) is ``mjcf_templates/fourbar.xml``;
:func:`build_mjcf` parses it with :mod:`xml.etree.ElementTree` and adds only what depends on the
design. No user text is pasted into strings: every attribute is a number written with ``repr`` (the
shortest decimal that round-trips a float64), so the file loads assembled to rounding.
(``MjSpec.to_xml`` writes 6 significant digits, a loop gap of about 1e-6 of the linkage size, which is
why the text is written here rather than by MjSpec.)

Model (``shared/notes/mujoco.md`` §2):

* Two open chains from the ground, all hinges about z: body ``crank`` at A0 with child ``coupler``,
  and body ``follower`` at B0. The loop is closed by the site-based ``<connect name="loop"
  site1="B_coupler" site2="B_follower">``.
* Bodies are drawn in the assembled configuration (body ``quat`` plus joint ``ref``), so ``qpos0`` is
  assembled and ``qpos`` holds: crank = absolute crank angle φ; coupler = the angle of the task's
  coupler frame relative to the crank frame (θ − φ); follower = absolute follower angle ψ (of B0→B).
  The keyframe ``start`` repeats that configuration.
* The ``coupler`` body frame IS the task's coupler frame (its origin is the pose reference point, the
  site ``ee``); the coupler hinge sits at the moving pivot ``a`` of that frame. So the coupler body
  pose is the coupler pose of :func:`pipeline.fourbar.configuration` — no offset.
* Sites: ``A0``, ``B0`` (ground pivots, world), ``A`` (crank tip), ``A_coupler``, ``B_coupler``,
  ``ee`` and ``feature_k`` (coupler), ``B_follower`` (follower tip).
* Drive: the joint equality ``drive`` on the crank, ``crank − qpos0 = polycoef[0]``; the simulation
  rewrites ``polycoef[0]`` (``model.equality("drive").data[0]``) every step.
* Mass (optional, for :mod:`pipeline.dynamics`): with ``inertials`` each body gets an ``<inertial>``
  (mass, centre, full inertia tensor in the body frame), which replaces the geoms' mass, and
  ``gravity`` sets the option's gravity in the x–y plane. Without them the text is what it always was
  (capsule masses from a size-scaled density, heavier below 1e-3 so that MuJoCo accepts the
  inertias; no gravity: a kinematic check).

Compile errors name the element (``Element name 'coupler', line …``), and an XML comment before each
body says which link it is.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .fourbar import FourBar, configuration
from .se2 import Array

#: The static MJCF part, located relative to the package.
TEMPLATE = Path(__file__).resolve().parent.parent / "mjcf_templates" / "fourbar.xml"

#: Link capsule radius, relative to the linkage size (:attr:`FourBar.size`).
LINK_RADIUS = 0.015
#: Site radius, relative to the linkage size.
SITE_RADIUS = 0.02
#: The template's solimp width (a length) is for a linkage of this size; it is rescaled to the design.
TEMPLATE_SIZE = 0.35
#: Link density scaled so that masses do not depend on the length unit: ``DENSITY · (TEMPLATE_SIZE/size)³``.
DENSITY = 1000.0
#: Below this linkage size the density grows by a further ``(MIN_INERTIA_SIZE/size)²``, so that the links'
#: smallest moment of inertia (about 1e-5 · size² at constant mass) stays near 1e-11 instead of falling
#: under MuJoCo's ``mjMINVAL`` (1e-15, refused at compile: a linkage 1e-5 long). Masses scaled alike do
#: not change a kinematic check's motion (no damping, no armature, no gravity): the solver's forces
#: scale with them.
MIN_INERTIA_SIZE = 1e-3
#: With an explicit ``timestep``, the equalities' time constant in timesteps. MuJoCo's ``refsafe``
#: floor is 2 steps; at 2 the virtual-work error of a dynamics sweep was 5–15× that at 4 (notes of
#: :mod:`pipeline.dynamics`), at 4 it is within 1e-3 of the peak torque.
SOLREF_TIMESTEPS = 4.0
#: Names of the bodies and joints (the same in :mod:`pipeline.trajectory`).
CRANK, COUPLER, FOLLOWER = "crank", "coupler", "follower"
#: Name of the optional motor flywheel body and joint (dynamics models only).
MOTOR = "motor"
#: Names of the loop closure and drive equalities, and of the start keyframe.
LOOP, DRIVE, START = "loop", "drive", "start"


@dataclass(frozen=True)
class Inertial:
    """Mass properties of one body in its own body frame: ``mass`` (> 0), ``center (2,)`` (in the
    drawing plane), ``tensor (3, 3)`` the inertia about the centre (symmetric, positive definite)."""

    mass: float
    center: tuple[float, float]
    tensor: tuple[tuple[float, float, float], ...]

    @property
    def izz(self) -> float:
        """The moment of inertia about the hinge axis z through the centre."""
        return float(self.tensor[2][2])


@dataclass(frozen=True)
class Assembly:
    """The assembled configuration the model is drawn in (radians, world frame).

    ``crank_angle`` φ0 (absolute, as given: not wrapped), ``sigma`` ±1, ``coupler_pose (3,)`` the pose
    of the task's coupler frame, ``follower_angle`` ψ0 (absolute), ``coupler_relative`` θ0 − φ0.
    """

    crank_angle: float
    sigma: float
    coupler_pose: np.ndarray
    follower_angle: float

    @property
    def coupler_relative(self) -> float:
        return float(self.coupler_pose[2] - self.crank_angle)

    @property
    def qpos(self) -> np.ndarray:
        """Joint values ``(3,)`` in the model's order (crank, coupler, follower)."""
        return np.array([self.crank_angle, self.coupler_relative, self.follower_angle])


def assemble(fourbar: FourBar, crank_angle: float, sigma: float) -> Assembly:
    """The analytic configuration at crank angle ``crank_angle`` on assembly sign ``sigma``.

    ``sigma`` 0 (exactly at a dead point) is taken as +1. Raises :class:`InputError` if the four-bar
    does not assemble there.
    """
    sig = 1.0 if sigma >= 0 else -1.0
    cfg = configuration(fourbar, crank_angle, sig)
    if not bool(cfg.valid) or not np.all(np.isfinite(cfg.pose)):
        raise InputError("crank_angle", f"the four-bar does not assemble at crank angle "
                         f"{math.degrees(crank_angle):.6g}°; choose one inside its crank range")
    B = complex(cfg.B)
    psi = math.atan2(B.imag - fourbar.ground[1][1], B.real - fourbar.ground[1][0])
    pose = np.array(cfg.pose, dtype=float)
    # the coupler angle continuous with the (unwrapped) crank angle
    pose[2] = crank_angle + math.remainder(pose[2] - crank_angle, 2.0 * math.pi)
    return Assembly(crank_angle=float(crank_angle), sigma=sig, coupler_pose=pose, follower_angle=psi)


def _num(*xs: float) -> str:
    """Numbers as MJCF text, each the shortest decimal that round-trips the float64."""
    return " ".join(repr(float(x)) for x in xs)


def _qz(angle: float) -> str:
    """The quaternion (w x y z) of a rotation by ``angle`` about z."""
    return _num(math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle))


def _rot(angle: float, v: ArrayLike) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    x, y = np.asarray(v, dtype=float)
    return np.array([c * x - s * y, s * x + c * y])


def _ground_link(world: ET.Element, name: str, pivot: Array, angle: float, length: float, rad: float,
                 tip: str) -> ET.Element:
    """A link hinged to the ground at ``pivot``, drawn at ``angle`` (body quat + joint ref, so the
    joint value is the absolute angle), with a capsule of material ``name`` and a site at its tip."""
    body = ET.SubElement(world, "body", name=name, pos=_num(pivot[0], pivot[1], 0.0), quat=_qz(angle))
    ET.SubElement(body, "joint", name=name, ref=_num(angle))
    ET.SubElement(body, "geom", name=name, type="capsule", material=name,
                  fromto=_num(0.0, 0.0, 0.0, length, 0.0, 0.0), size=_num(rad))
    ET.SubElement(body, "site", name=tip, pos=_num(length, 0.0, 0.0))
    return body


def build_mjcf(
    fourbar: FourBar,
    crank_angle: float,
    sigma: float,
    *,
    feature_points: ArrayLike | None = None,
    template: str | os.PathLike[str] | None = None,
    inertials: dict[str, Inertial] | None = None,
    gravity: ArrayLike | None = None,
    motor_inertia: float | None = None,
    timestep: float | None = None,
    qvel: ArrayLike | None = None,
) -> str:
    """MJCF text of ``fourbar`` drawn assembled at crank angle φ0 = ``crank_angle`` on sign σ0.

    ``feature_points (K, 2)`` (coupler frame) add sites ``feature_0 …``. ``inertials`` (by body name:
    ``crank``, ``coupler``, ``follower``; body frames as in the module doc) and ``gravity (2,)`` (world
    x–y) give the bodies their masses and the model its gravity (module doc). ``motor_inertia``
    (kg·m², > 0) adds the motor: a flywheel body ``motor`` hinged at A0 (joint ``motor``, drawn at φ0)
    that the drive then couples to the crank (``crank − φ0 = motor − φ0``), so a flywheel much heavier
    than the linkage turns the crank at its own, constant speed; the solver then starts cold at every
    step (its warm start is accepted at once when the flywheel dominates the mean inertia, which scales
    the convergence test). ``timestep`` (s) replaces the template's, and the equalities' time constant
    becomes ``SOLREF_TIMESTEPS`` of it. ``qvel`` (rad/s, one per joint in the order crank, coupler,
    follower, motor) gives the keyframe ``start`` its joint speeds, so that the model opened alone
    starts moving as the simulation did. The text loads with
    ``mujoco.MjModel.from_xml_path`` and opens in ``python -m mujoco.viewer --mjcf=FILE``.
    Raises :class:`InputError` for a four-bar that is not finite or does not assemble at φ0.
    """
    if not fourbar.is_finite():
        raise InputError("fourbar", "has non-finite or non-positive parameters; cannot build a model")
    asm = assemble(fourbar, crank_angle, sigma)
    size = fourbar.size
    rad = LINK_RADIUS * size
    root = ET.parse(os.fspath(template or TEMPLATE)).getroot()
    root.set("model", "fourbar")

    # design-dependent defaults: sizes, density and the solimp width scale with the linkage
    default = root.find("default")
    assert default is not None, "template has no <default>"
    try:
        density = DENSITY * (TEMPLATE_SIZE / size) ** 3 * max(1.0, MIN_INERTIA_SIZE / size) ** 2
    except OverflowError:  # (a linkage below about 1e-100 of the template's size)
        raise ModelError(f"the four-bar is {size:.3g} long: the density that gives its links their masses "
                         "is beyond floating point") from None
    default.find("geom").set("density", _num(density))  # type: ignore[union-attr]
    default.find("site").set("size", _num(SITE_RADIUS * size))  # type: ignore[union-attr]
    eqd = default.find("equality")
    assert eqd is not None, "template has no <default><equality>"
    solimp = [float(v) for v in eqd.get("solimp", "0.99 0.999 0.001 0.5 2").split()]
    solimp[2] *= size / TEMPLATE_SIZE
    eqd.set("solimp", _num(*solimp))

    A0, B0 = (np.asarray(p, dtype=float) for p in fourbar.ground)
    a, b = (np.asarray(p, dtype=float) for p in fourbar.coupler)
    phi0, psi0, th0 = asm.crank_angle, asm.follower_angle, float(asm.coupler_pose[2])
    pts = np.array([A0, B0, *(asm.coupler_pose[:2] + _rot(th0, p) for p in (a, b))])
    center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    extent = float(np.max(np.ptp(pts, axis=0))) + 2.0 * max(fourbar.crank, fourbar.follower) + size
    ET.SubElement(root, "statistic", center=_num(center[0], center[1], 0.0), extent=_num(extent),
                  meansize=_num(rad * 4))

    option = root.find("option")
    assert option is not None, "template has no <option>"
    if gravity is not None:
        g = np.asarray(gravity, dtype=float).reshape(2)
        option.set("gravity", _num(g[0], g[1], 0.0))
    if timestep is not None:
        option.set("timestep", _num(timestep))
        sr = eqd.get("solref", "0.004 1").split()
        eqd.set("solref", _num(SOLREF_TIMESTEPS * float(timestep), float(sr[1])))
    if motor_inertia is not None:
        flag = option.find("flag")
        if flag is None:
            flag = ET.SubElement(option, "flag")
        flag.set("warmstart", "disable")

    world = root.find("worldbody")
    assert world is not None, "template has no <worldbody>"
    floor = world.find("geom[@name='floor']")
    if floor is not None:
        floor.set("size", _num(extent, extent, 0.1 * extent))
        floor.set("pos", _num(center[0], center[1], -4.0 * rad))
    world.append(ET.Comment(" ground link A0-B0 (fixed) "))
    ET.SubElement(world, "geom", name="ground", type="capsule", material="ground",
                  fromto=_num(A0[0], A0[1], 0.0, B0[0], B0[1], 0.0), size=_num(0.5 * rad))
    ET.SubElement(world, "site", name="A0", pos=_num(A0[0], A0[1], 0.0))
    ET.SubElement(world, "site", name="B0", pos=_num(B0[0], B0[1], 0.0))

    world.append(ET.Comment(f" crank: the driven link A0-A, length {fourbar.crank!r} "))
    crank = _ground_link(world, CRANK, A0, phi0, fourbar.crank, rad, tip="A")

    # the coupler body frame is the task's coupler frame, placed in the crank frame
    crank.append(ET.Comment(" coupler: frame = the task's coupler frame; hinge at the moving pivot a "))
    rel = _rot(-phi0, asm.coupler_pose[:2] - A0)
    coupler = ET.SubElement(crank, "body", name=COUPLER, pos=_num(rel[0], rel[1], 0.0),
                            quat=_qz(th0 - phi0))
    ET.SubElement(coupler, "joint", name=COUPLER, pos=_num(a[0], a[1], 0.0), ref=_num(th0 - phi0))
    ET.SubElement(coupler, "geom", name=COUPLER, type="capsule", material="coupler",
                  fromto=_num(a[0], a[1], 0.0, b[0], b[1], 0.0), size=_num(rad))
    for k, p in enumerate((a, b)):  # the web to the pose reference point, if it is off the pins
        if np.hypot(*p) > 2.0 * rad:
            ET.SubElement(coupler, "geom", name=f"coupler_web{k}", type="capsule", material="coupler",
                          fromto=_num(p[0], p[1], 0.0, 0.0, 0.0, 0.0), size=_num(0.5 * rad))
    ET.SubElement(coupler, "site", name="A_coupler", pos=_num(a[0], a[1], 0.0))
    ET.SubElement(coupler, "site", name="B_coupler", pos=_num(b[0], b[1], 0.0))
    ET.SubElement(coupler, "site", name="ee", pos=_num(0.0, 0.0, 0.0), rgba="0.1 0.1 0.9 1")
    if feature_points is not None:
        fp = np.asarray(feature_points, dtype=float).reshape(-1, 2)
        for k, p in enumerate(fp):
            ET.SubElement(coupler, "site", name=f"feature_{k}", pos=_num(p[0], p[1], 0.0),
                          rgba="0.6 0.1 0.9 1")

    world.append(ET.Comment(f" follower: link B0-B, length {fourbar.follower!r} "))
    _ground_link(world, FOLLOWER, B0, psi0, fourbar.follower, rad, tip="B_follower")

    if motor_inertia is not None:
        world.append(ET.Comment(" motor: a flywheel at A0 that the drive couples to the crank "))
        motor = ET.SubElement(world, "body", name=MOTOR, pos=_num(A0[0], A0[1], 0.0), quat=_qz(phi0))
        ET.SubElement(motor, "joint", name=MOTOR, ref=_num(phi0))
        m_i = float(motor_inertia)
        _set_inertial(motor, Inertial(mass=1.0, center=(0.0, 0.0),
                                      tensor=((m_i, 0.0, 0.0), (0.0, m_i, 0.0), (0.0, 0.0, m_i))))

    eq = ET.SubElement(root, "equality")
    eq.append(ET.Comment(" loop closure: the coupler's B onto the follower's B "))
    ET.SubElement(eq, "connect", name=LOOP, site1="B_coupler", site2="B_follower")
    eq.append(ET.Comment(" crank drive: crank - qpos0 = polycoef[0], rewritten every step "))
    if motor_inertia is None:
        ET.SubElement(eq, "joint", name=DRIVE, joint1=CRANK, polycoef=_num(0, 0, 0, 0, 0))
    else:
        eq.append(ET.Comment(" crank - qpos0 = motor - qpos0 (the motor's flywheel sets the speed) "))
        ET.SubElement(eq, "joint", name=DRIVE, joint1=CRANK, joint2=MOTOR, polycoef=_num(0, 1, 0, 0, 0))

    bodies = {b.get("name"): b for b in root.iter("body")}
    for name, inertial in (inertials or {}).items():
        if name not in (CRANK, COUPLER, FOLLOWER):
            raise InputError("inertials", f"{name!r} is not a link; give crank, coupler or follower")
        _set_inertial(bodies[name], inertial)

    key = ET.SubElement(root, "keyframe")
    qpos = asm.qpos if motor_inertia is None else np.append(asm.qpos, phi0)
    start = ET.SubElement(key, "key", name=START, qpos=_num(*qpos))
    if qvel is not None:
        start.set("qvel", _num(*np.asarray(qvel, dtype=float).reshape(len(qpos))))
    ET.indent(root, "  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def _set_inertial(body: ET.Element, inertial: Inertial) -> None:
    """Insert ``<inertial pos mass fullinertia>`` as the body's first child (MJCF order: it replaces
    the geoms' mass and inertia)."""
    t = np.asarray(inertial.tensor, dtype=float)
    el = ET.Element("inertial", pos=_num(inertial.center[0], inertial.center[1], 0.0),
                    mass=_num(inertial.mass),
                    fullinertia=_num(t[0, 0], t[1, 1], t[2, 2], t[0, 1], t[0, 2], t[1, 2]))
    body.insert(0, el)


class ModelError(ValueError):
    """MuJoCo cannot compile the model (e.g. a degenerate four-bar: coincident pins give a body without
    positive inertia). The message is MuJoCo's, which names the element and line."""


def compile_model(xml: str) -> mujoco.MjModel:
    """Compile MJCF text; :class:`ModelError` (MuJoCo's error names the element and line)."""
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ModelError(str(e)) from None


def write_mjcf(path: str | os.PathLike[str], xml: str) -> None:
    """Write the MJCF text to ``path`` (UTF-8), whole or not at all
    (:func:`pipeline.paths.write_atomically`)."""
    from .paths import write_atomically

    write_atomically(path, xml)


def loop_gap(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """The loop-closure gap ``|B_coupler − B_follower|`` of the current positions (after
    ``mj_kinematics``)."""
    del model
    return float(np.linalg.norm(data.site("B_coupler").xpos - data.site("B_follower").xpos))
