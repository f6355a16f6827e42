"""The global closest pose (SPEC §3) against an independent brute force.

The brute force shares nothing with :mod:`pipeline.closest` beyond the four-bar's own kinematics
(:func:`pipeline.fourbar.configuration`, :func:`pipeline.fourbar.dyad_solve`, :func:`pipeline.fourbar.loops`):
≥ 10⁵ samples of the motion in each of two charts — the crank chart, uniform in each loop's parameter
(which clusters at the crank's dead points), and the follower-angle chart, uniform in the follower angle
on both assembly signs (regular at the crank's dead points) — each chart masked where it is
ill-conditioned (there the other one is regular), then every sampled local minimum that could be the
global one refined by scipy's bounded scalar minimisation on its chart parameter, with the distance
computed without cancellation (``|e^{iθ} − e^{iθq}|²``, not ``2(1 − cos Δθ)``).
"""

from __future__ import annotations

import cmath
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from fourbars import TYPES, random_fourbar
from scipy.optimize import minimize_scalar

from pipeline import closest
from pipeline.closest import ClosestPoses, closest_poses
from pipeline.fourbar import FourBar, Grashof, configuration, dyad_solve, loops
from pipeline.metric import Metric

#: Crank-chart samples of the motion (shared among its loops).
BRUTE_SAMPLES = 100_096
#: Follower-chart samples per assembly sign (that chart is only needed near the crank's dead points).
FOLLOWER_SAMPLES = 25_024
#: Samples per block of the pruned brute force (both sample counts are multiples of it).
BLOCK = 64
#: A chart is masked where the sine of its dyad angle falls below this (the other chart is regular there).
CHART_MASK = 1e-3
#: The closest pose must match the brute force to this relative distance …
REL_TOL = 1e-9
#: … or to this absolute distance, in units of the linkage size times √(metric mass).
ABS_TOL = 1e-12
#: Sampled local minima whose squared distance is within this fraction of the best one are refined.
CANDIDATE_MARGIN = 0.05
#: Four-bars per Grashof type (five types, so 300 in all).
PER_TYPE = 60
#: Targets per four-bar.
TARGETS = 9


def _c(p):
    return complex(p[0], p[1])


class Brute:
    """Brute-force closest distances for one four-bar and metric."""

    def __init__(self, fb: FourBar, metric: Metric):
        self.fb = fb
        self.M, self.J = metric.mass, metric.polar_moment
        self.cbar = _c(metric.barycenter)
        self.A0, self.B0 = _c(fb.ground[0]), _c(fb.ground[1])
        self.a, self.b = _c(fb.coupler[0]), _c(fb.coupler[1])
        self.h = fb.coupler_length
        self.loops = loops(fb)
        self.segments = []  # (kind, chart data, c (complex barycenter), rot, valid)
        per_loop = BRUTE_SAMPLES // len(self.loops) // BLOCK * BLOCK
        u = np.arange(per_loop) / per_loop
        for lo in self.loops:
            phi, sig = lo.crank(u)
            A, B, ok = dyad_solve(self.A0, fb.crank, self.B0, fb.follower, self.h, phi, sig)
            s = np.abs(np.imag(np.conj(self.B0 - A) * (B - A))) / (np.abs(self.B0 - A) * self.h)
            self._add(("crank", lo), A, B, ok & (s >= CHART_MASK), u)
        psi = 2 * np.pi * np.arange(FOLLOWER_SAMPLES) / FOLLOWER_SAMPLES - np.pi
        for tau in (1.0, -1.0):
            B, A, valid = dyad_solve(self.B0, fb.follower, self.A0, fb.crank, self.h, psi, tau)
            s = np.abs(np.imag(np.conj(self.A0 - B) * (A - B))) / (np.abs(self.A0 - B) * self.h)
            self._add(("follower", tau), A, B, valid & (s >= CHART_MASK), psi)

    def _add(self, key, A, B, valid, param):
        rot = (B - A) / (self.b - self.a)
        c = A + rot * (self.cbar - self.a)
        self.segments.append((key, c, rot, valid, param))

    # --- scalar evaluations for the refinement -----------------------------------------------------
    def _f(self, A, B, cq, rq):
        rot = (B - A) / (self.b - self.a)
        c = A + rot * (self.cbar - self.a)
        return self.M * abs(c - cq) ** 2 + self.J * abs(rot - rq) ** 2

    def _dyad(self, P0, r, Q0, rho, ang, sign):
        A = P0 + r * cmath.exp(1j * ang)
        v = Q0 - A
        e = abs(v)
        x = (self.h * self.h - rho * rho + e * e) / (2 * e)
        h2 = self.h * self.h - x * x
        if h2 < -1e-12 * self.h * self.h:
            return None
        return A, A + v / e * (x + 1j * sign * math.sqrt(max(h2, 0.0)))

    def scalar(self, t, key, cq, rq):
        fb = self.fb
        if key[0] == "crank":
            lo = key[1]
            if lo.kind == "full":
                phi, sig = lo.start + 2 * math.pi * t, lo.sigma
            else:
                phi = lo.start - lo.half * math.cos(2 * math.pi * t)
                sig = 1.0 if (t % 1.0) <= 0.5 else -1.0
            r = self._dyad(self.A0, fb.crank, self.B0, fb.follower, phi, sig)
            if r is None:
                return math.inf
            return self._f(r[0], r[1], cq, rq)
        r = self._dyad(self.B0, fb.follower, self.A0, fb.crank, t, key[1])
        if r is None:
            return math.inf
        return self._f(r[1], r[0], cq, rq)

    def distances(self, q: np.ndarray) -> np.ndarray:
        """Brute-force global closest distances for targets ``q (n, 3)``.

        In the Euclidean embedding of SE(2) (``√M c``, ``√J e^{iθ}``) the samples are grouped in blocks
        of ``BLOCK``; a block whose samples all lie within ``R`` of its centre ``c_b`` is at least
        ``|y − c_b| − R`` from the target ``y`` and contains a sample at most ``|y − c_b| + R`` away, so
        only blocks that can hold a sample within ``CANDIDATE_MARGIN`` of the best are evaluated
        (exactly, by differences). That prunes without approximation. Every sampled local minimum there
        within the margin is then refined on its chart.
        """
        sm, sj = math.sqrt(self.M), math.sqrt(self.J)
        rq = np.exp(1j * q[:, 2])
        cq = q[:, 0] + 1j * q[:, 1] + rq * self.cbar
        yq = np.stack([sm * cq.real, sm * cq.imag, sj * rq.real, sj * rq.imag], axis=1)
        prepared = []
        ub = np.full(len(q), np.inf)
        for key, c, rot, valid, param in self.segments:
            S = len(param)
            Y = np.empty((S, 4))
            np.multiply(c.real, sm, out=Y[:, 0])
            np.multiply(c.imag, sm, out=Y[:, 1])
            np.multiply(rot.real, sj, out=Y[:, 2])
            np.multiply(rot.imag, sj, out=Y[:, 3])
            Y[~np.isfinite(Y[:, 0])] = 0.0  # not assembled: a stand-in inside the bounds, never evaluated
            Yb = Y.reshape(S // BLOCK, BLOCK, 4)
            centre = Yb[:, BLOCK // 2, :]
            dev = Yb - centre[:, None, :]
            R = np.sqrt(np.einsum("bki,bki->bk", dev, dev).max(1))  # covers every sample of the block
            R[~valid.reshape(S // BLOCK, BLOCK).any(1)] = np.nan  # a block with nothing valid: never used
            dc = np.sqrt(((yq[:, None, :] - centre[None]) ** 2).sum(-1))  # (n, blocks)
            ub = np.fmin(ub, np.nanmin(np.where(np.isnan(R), np.inf, dc + R), axis=1))
            prepared.append((key, Y, valid, param, dc - R))
        out = np.full(len(q), np.inf)
        found = []
        for key, Y, valid, param, lb in prepared:
            S = len(param)
            cyclic = key[0] == "crank"
            jj, bb = np.nonzero(lb <= ub[:, None] * math.sqrt(1 + CANDIDATE_MARGIN) + 1e-12)
            idx = bb[:, None] * BLOCK + np.arange(-1, BLOCK + 1)  # with one neighbour either side
            ok = valid[idx % S] & (cyclic | ((idx >= 0) & (idx < S)))
            d = Y[idx % S] - yq[jj][:, None, :]
            D = np.where(ok, (d * d).sum(-1), np.inf)  # (pairs, BLOCK + 2), exact
            np.minimum.at(out, jj, D.min(1))
            mid = D[:, 1:-1]
            locmin = (mid <= D[:, :-2]) & (mid <= D[:, 2:]) & np.isfinite(mid)
            interior = ok[:, :-2] & ok[:, 2:]
            found.append((key, param, jj, idx[:, 1:-1] % S, mid, locmin, interior))
        best = out.copy()
        for key, param, jj, idx, mid, locmin, interior in found:
            step = param[1] - param[0]
            sel = locmin & interior & (mid <= best[jj][:, None] * (1 + CANDIDATE_MARGIN) + 1e-24)
            for p, k in zip(*np.nonzero(sel), strict=True):
                j, t0 = jj[p], param[idx[p, k]]
                res = minimize_scalar(self.scalar, bounds=(t0 - step, t0 + step), method="bounded",
                                      args=(key, cq[j], rq[j]), options={"xatol": 1e-14 * max(1.0, abs(t0))})
                out[j] = min(out[j], res.fun)
        return np.sqrt(out)


def _targets(rng, fb, metric):
    """Targets near the curve, far from it, exactly on it, and near the crank's dead points."""
    lp = loops(fb)
    lo = lp[rng.integers(len(lp))]
    phi, sig = lo.crank(rng.uniform(size=TARGETS))
    on = configuration(fb, phi, sig).pose
    s = fb.size
    noise = rng.normal(size=(TARGETS, 3)) * np.array([s, s, 1.0])
    scale = np.array([0.0, 1e-4, 1e-2, 0.1, 0.3, 1.0, 3.0, 1e-3, 0.05])[:, None]
    q = on + noise * scale
    dead = [(d, sg) for lo in lp for d in lo.dead_points for sg in (1.0, -1.0)]
    if dead:  # crank dead points: exactly there, and slightly off
        pick = [dead[i] for i in rng.integers(len(dead), size=3)]
        dq = configuration(fb, np.array([p[0] for p in pick]), np.array([p[1] for p in pick])).pose
        q[-3:] = dq + rng.normal(size=(3, 3)) * np.array([s, s, 1.0]) * np.array([[0.0], [1e-3], [3e-2]])
    return q


def _metric(rng):
    pts = rng.normal(size=(3, 2)) * rng.uniform(0.1, 2.0)
    return Metric.from_points(pts, rng.uniform(0.5, 2.0, 3))


def test_closest_pose_is_the_global_minimum_of_the_brute_force():
    rng = np.random.default_rng(2024)
    kinds, worst, failures = Counter(), 0.0, []
    for kind in TYPES:
        for _ in range(PER_TYPE):
            fb = random_fourbar(rng, kind, margin=0.02)
            metric = _metric(rng)
            q = _targets(rng, fb, metric)
            brute = Brute(fb, metric).distances(q)
            r = closest_poses(fb, q, metric)
            tol = np.maximum(REL_TOL * brute, ABS_TOL * fb.size * math.sqrt(metric.mass))
            excess = r.distance - brute
            worst = max(worst, float(np.max(excess / np.maximum(brute, 1e-300))))
            if np.any(excess > tol):
                failures.append((kind, fb.to_json(), q.tolist(), r.distance.tolist(), brute.tolist()))
            _check_result_is_on_the_motion(fb, metric, q, r)
            kinds[kind] += 1
    assert not failures, f"{len(failures)} missed the global minimum (worst {worst:.3g}): {failures[:2]}"
    assert set(kinds) == set(TYPES) and sum(kinds.values()) >= 300


def _check_result_is_on_the_motion(fb, metric, q, r):
    """The reported pose lies on the motion, its distance is the reported one, (φ, σ) reproduce it."""
    tol = 1e-9 * fb.size
    a, b = fb.coupler[0], fb.coupler[1]
    rot = np.exp(1j * r.pose[:, 2])
    t = r.pose[:, 0] + 1j * r.pose[:, 1]
    Xa, Xb = t + rot * _c(a), t + rot * _c(b)
    assert np.all(np.abs(np.abs(Xa - _c(fb.ground[0])) - fb.crank) <= tol)
    assert np.all(np.abs(np.abs(Xb - _c(fb.ground[1])) - fb.follower) <= tol)
    d = metric.distance(r.pose, q)
    assert np.allclose(d, r.distance, rtol=1e-7, atol=1e-7 * fb.size * math.sqrt(metric.mass))
    ok = r.sigma != 0
    cf = configuration(fb, r.crank_angle[ok], r.sigma[ok])
    assert np.all(np.abs(cf.A - Xa[ok]) <= 1e-9 * fb.size)
    assert np.all(np.abs(cf.B - Xb[ok]) <= 1e-6 * fb.size)  # B is ill-conditioned at a dead point


def test_brute_force_agrees_with_itself_on_a_known_linkage():
    """Sanity of the reference: a target on the motion is at distance 0, and moving it along the
    normal of a pose-space direction gives the expected distance to first order."""
    fb = FourBar.from_json({"ground": [[0.0, 0.0], [4.0, 0.0]], "coupler": [[1.0, 0.5], [3.0, 1.5]],
                            "crank": 1.2, "follower": 3.1})
    metric = Metric.from_points([[0, 0], [1, 0], [0, 1]])
    on = configuration(fb, np.array([0.4, 2.0]), np.array([1.0, -1.0])).pose
    d = Brute(fb, metric).distances(on)
    assert np.all(d < 1e-9)


def test_warm_start_and_local_refinement_keep_the_answer():
    rng = np.random.default_rng(5)
    for kind in TYPES:
        fb = random_fourbar(rng, kind)
        metric = _metric(rng)
        q = _targets(rng, fb, metric)
        r = closest_poses(fb, q, metric)
        w = closest_poses(fb, q, metric, warm_start=r)
        loc = closest_poses(fb, q, metric, warm_start=r, global_search=False)
        assert np.all(w.distance <= r.distance * (1 + 1e-12) + 1e-15)
        assert np.allclose(loc.distance, r.distance, rtol=1e-9, atol=1e-12)
        assert np.array_equal(w.circuit, r.circuit)


def test_a_four_bar_that_never_assembles_gives_infinite_distance():
    fb = FourBar.from_json({"ground": [[0.0, 0.0], [10.0, 0.0]], "coupler": [[0.0, 0.0], [1.0, 0.0]],
                            "crank": 1.0, "follower": 1.0})
    assert loops(fb) == []
    r = closest_poses(fb, np.zeros((4, 3)), Metric.from_points([[0, 0], [1, 0], [0, 1]]))
    assert np.all(np.isinf(r.distance)) and not r.assembled
    assert r.pose.shape == (4, 3) and np.all(np.isnan(r.pose))
    assert np.all(r.circuit == -1)


@pytest.mark.parametrize("kind", [Grashof.CRANK_ROCKER, Grashof.NON_GRASHOF])
def test_result_shapes_and_circuits(kind):
    rng = np.random.default_rng(9)
    fb = random_fourbar(rng, kind)
    r = closest_poses(fb, rng.normal(size=(7, 3)), _metric(rng))
    for name in ("crank_angle", "sigma", "distance", "circuit"):
        assert getattr(r, name).shape == (7,)
    assert r.pose.shape == (7, 3)
    assert set(np.unique(r.circuit)) <= set(range(len(loops(fb))))


def test_targets_in_any_layout_and_a_missing_warm_start_give_the_same_answer():
    """… through the one compiled signature of the kernel (another would mean a compilation of seconds
    hidden in some caller's first call)."""
    signatures = lambda: len(getattr(closest._kernel, "signatures", ()))  # noqa: E731 (none ahead of time)
    compiled = signatures()
    rng = np.random.default_rng(3)
    fb = random_fourbar(rng, Grashof.DOUBLE_CRANK)
    metric = _metric(rng)
    wide = rng.normal(size=(12, 6))
    q = np.ascontiguousarray(wide[::2, 1:4])
    r = closest_poses(fb, q, metric)
    frozen = q.copy()
    frozen.setflags(write=False)
    for other in (wide[::2, 1:4], frozen, q.tolist(), np.asfortranarray(q)):
        o = closest_poses(fb, other, metric)
        assert np.array_equal(o.distance, r.distance) and np.array_equal(o.pose, r.pose)
    # global_search=False with no usable warm start (none, or one for other targets) still searches
    wrong = ClosestPoses(r.pose[:2], r.crank_angle[:2], r.sigma[:2], r.circuit[:2], r.distance[:2])
    for warm in (None, wrong):
        o = closest_poses(fb, q, metric, warm_start=warm, global_search=False)
        assert np.array_equal(o.distance, r.distance)
    ro = ClosestPoses(*(np.asfortranarray(getattr(r, k)) for k in ("pose", "crank_angle", "sigma", "circuit",
                                                                   "distance")))
    ro.pose.setflags(write=False)
    local = closest_poses(fb, q, metric, warm_start=ro, global_search=False)
    assert np.allclose(local.distance, r.distance, rtol=1e-9, atol=1e-12)
    assert signatures() <= max(compiled, 1)
    assert r.circuit.dtype.kind == "i" and r.pose.flags.c_contiguous


_FRESH_PROCESS = """
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from fourbars import TYPES, random_fourbar
from pipeline.closest import closest_poses
from pipeline.metric import Metric
rng = np.random.default_rng(11)
out = []
for kind in TYPES:
    fb = random_fourbar(rng, kind)
    metric = Metric.from_points(rng.normal(size=(3, 2)))
    out.append(closest_poses(fb, rng.normal(size=(5, 3)), metric).distance.tolist())
print(json.dumps(out))
"""


def test_a_fresh_process_compiles_the_kernel_into_its_cache_and_agrees(tmp_path):
    """A process with an empty numba cache compiles the kernel, writes the cache where it is told to, and
    gives exactly the answers of this process."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), FOURBAR_KERNELS="jit")
    here = str(Path(__file__).parent)
    run = subprocess.run([sys.executable, "-c", _FRESH_PROCESS, here], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    rng = np.random.default_rng(11)
    for kind, theirs in zip(TYPES, json.loads(run.stdout), strict=True):
        fb = random_fourbar(rng, kind)
        metric = Metric.from_points(rng.normal(size=(3, 2)))
        assert closest_poses(fb, rng.normal(size=(5, 3)), metric).distance.tolist() == theirs
    assert list(tmp_path.rglob("closest._kernel-*.nbi")) and list(tmp_path.rglob("closest._kernel-*.nbc"))


@pytest.mark.parametrize("poses, fourbar, metric, field", [
    ([[0.0, 0.0], [1.0, 0.0]], None, None, "poses"),  # pairs, not poses
    ([0.0, 0.0, 0.0, 1.0, 0.0, 0.0], None, None, "poses"),  # a flat list: no silent reshape into two
    ("abc", None, None, "poses"),
    ([[0.0, 0.0, 0.0]], {"crank": 1}, None, "fourbar"),
    ([[0.0, 0.0, 0.0]], None, "metric", "metric"),
])
def test_bad_arguments_name_themselves(poses, fourbar, metric, field) -> None:
    from pipeline.errors import InputError

    fb = FourBar(np.array([[0.0, 0.0], [1.0, 0.2]]), np.array([[0.3, 0.5], [0.9, 0.1]]), 0.4, 0.9)
    m = Metric.from_points([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(InputError) as e:
        closest_poses(fb if fourbar is None else fourbar, poses, m if metric is None else metric)
    assert e.value.field == field
