"""Generate ``tests/data/defect_corpus.json``: four-bars with target poses and defect labels.

Run ``python tests/make_defect_corpus.py`` (deterministic, seed below). The labels come from the
construction, not from the detector: each pose is sampled on a known circuit (loop index of
:func:`pipeline.fourbar.loops`) at a known loop parameter u, so its branch is known (u in (0, ½): branch
0, (½, 1): branch 1 on a rocking loop, exactly 0 or ½: a dead point, both branches; a fully turning
crank has branch 0 only). Perturbed poses are kept only when the construction is unambiguous: every
configuration of another circuit (or branch) is at least ``SEPARATION`` times farther from the pose
than the perturbation (checked against a dense sampling of the motion).

Expected defects: circuit = more than one circuit label; branch = one circuit and no branch common to
all targets; order (ordered cases) = several circuits, or starting at the first target and moving one
way round the loop the forward offsets ``(u_j − u_0) mod 1`` are not non-decreasing (brute force over
both directions).

Cases cover every Grashof type and non-Grashof: one circuit / two circuits, one branch / two branches,
exact and perturbed poses, poses near and exactly at crank dead points, ordered (in order, reversed,
shuffled) and unordered tasks.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from pipeline.fourbar import FourBar, Grashof, configuration, grashof, grashof_margin, loops  # noqa: E402
from pipeline.metric import Metric  # noqa: E402

SEED = 20261213
FOURBARS_PER_TYPE = 6
#: Relative size of a perturbation (positions: times the linkage size; angles: radians).
PERTURBATION = 2e-3
#: Another circuit/branch must be this many times farther than the perturbation.
SEPARATION = 8.0
#: Dense samples per loop for the separation check.
DENSE = 4000
#: Loop-parameter offsets from a dead point for "near dead point" poses.
NEAR_DEAD = (1e-3, 3e-3)
#: Digits kept in the file.
DIGITS = 10

TYPES = (Grashof.CRANK_ROCKER, Grashof.DOUBLE_CRANK, Grashof.DOUBLE_ROCKER, Grashof.ROCKER_CRANK,
         Grashof.NON_GRASHOF)


def random_fourbar(rng: np.random.Generator, kind: Grashof) -> FourBar:
    """A random four-bar of Grashof type ``kind`` with a clear margin from a change point."""
    while True:
        L = rng.uniform(1.0, 4.0, size=4)  # ground, crank, coupler, follower
        if kind != Grashof.NON_GRASHOF:
            order = {"crank-rocker": 1, "double-crank": 0, "double-rocker": 2, "rocker-crank": 3}[kind]
            L[order] = rng.uniform(0.4, 1.2)
        g, r1, h, r2 = L
        gamma = rng.uniform(-np.pi, np.pi)
        A0 = rng.uniform(-2, 2, size=2)
        B0 = A0 + g * np.array([np.cos(gamma), np.sin(gamma)])
        a = rng.uniform(-1.5, 1.5, size=2)
        beta = rng.uniform(-np.pi, np.pi)
        b = a + h * np.array([np.cos(beta), np.sin(beta)])
        fb = FourBar(np.array([A0, B0]), np.array([a, b]), r1, r2)
        if grashof(fb) == kind and abs(grashof_margin(fb)) > 0.15 * sum(L):
            return fb


def sample(fb: FourBar, loop: int, u: np.ndarray) -> np.ndarray:
    lo = loops(fb)[loop]
    phi, sig = lo.crank(u)
    return configuration(fb, phi, sig).pose


def branch_label(fb: FourBar, loop: int, u: float) -> list[int]:
    lo = loops(fb)[loop]
    if lo.kind == "full":
        return [0]
    u = u % 1.0
    if u == 0.0 or u == 0.5:
        return [0, 1]
    return [0] if u < 0.5 else [1]


def expected_order(circuits: list[int], u: list[float]) -> bool:
    """True when the ordered task has an order defect (brute force, module doc)."""
    if len(set(circuits)) > 1:
        return True
    u0 = u[0]
    for direction in (1, -1):
        off = [((direction * (x - u0)) % 1.0) for x in u]
        off = [0.0 if o > 1 - 1e-12 else o for o in off]
        if all(off[i] <= off[i + 1] + 1e-12 for i in range(len(off) - 1)):
            return False
    return True


def separated(fb: FourBar, poses: np.ndarray, circuits: list[int], branches: list[list[int]],
              pert: np.ndarray) -> bool:
    """Every other circuit/branch is ≥ SEPARATION × the perturbation distance away (dense check)."""
    metric = Metric.default_for(poses)
    lp = loops(fb)
    u = (np.arange(DENSE) + 0.5) / DENSE
    floor = 1e-4 * fb.size * np.sqrt(metric.mass)
    for j, p in enumerate(poses):
        d_pert = max(float(pert[j]), floor)
        for k, lo in enumerate(lp):
            phi, sig = lo.crank(u)
            cfg = configuration(fb, phi, sig)
            d = metric.distance(cfg.pose, p[None, :])
            if lo.kind == "full":
                other = np.full(DENSE, k != circuits[j])
            else:
                br = np.where(u < 0.5, 0, 1)
                other = (k != circuits[j]) | ~np.isin(br, branches[j])
            if np.any(other) and np.nanmin(np.where(other, d, np.inf)) < SEPARATION * d_pert:
                return False
    return True


def make_case(fb: FourBar, kind: Grashof, scenario: str, loops_u: list[tuple[int, float]],
              rng: np.random.Generator, perturb: bool, ordered: bool) -> dict | None:
    poses = np.array([sample(fb, k, np.array([u]))[0] for k, u in loops_u])
    circuits = [k for k, _ in loops_u]
    branches = [branch_label(fb, k, u) for k, u in loops_u]
    pert = np.zeros(len(poses))
    if perturb:
        metric0 = Metric.default_for(poses)
        noise = rng.normal(size=poses.shape) * PERTURBATION * np.array([fb.size, fb.size, 1.0])
        moved = poses + noise
        pert = metric0.distance(moved, poses)
        poses = moved
    if not separated(fb, poses, circuits, branches, pert):
        return None
    circuit_defect = len(set(circuits)) > 1
    common = set.intersection(*(set(b) for b in branches))
    return {
        "name": f"{kind}-{scenario}",
        "grashof": str(kind),
        "scenario": scenario,
        "perturbed": perturb,
        "ordered": ordered,
        "fourbar": _round(fb.to_json()),
        "poses": _round(poses.tolist()),
        "labels": {
            "circuit": circuits,
            "branches": branches,
            "u": [float(u) for _, u in loops_u],
        },
        "expected": {
            "circuit": circuit_defect,
            "branch": (not circuit_defect) and not common,
            "order": expected_order(circuits, [u for _, u in loops_u]) if ordered else False,
        },
    }


def _round(x):
    if isinstance(x, float):
        return float(f"{x:.{DIGITS}g}")
    if isinstance(x, list):
        return [_round(v) for v in x]
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    return x


def scenarios(fb: FourBar, rng: np.random.Generator) -> list[tuple[str, list[tuple[int, float]], bool, bool]]:
    """``(name, [(loop, u), …], perturbed, ordered)`` for the scenarios that apply to this four-bar."""
    lp = loops(fb)
    rock = lp[0].kind == "rock"
    out = []
    n = int(rng.integers(4, 7))

    def branch_u(m: int, branch: int) -> list[float]:
        lo, hi = (0.03, 0.47) if branch == 0 else (0.53, 0.97)
        if not rock:
            lo, hi = 0.0, 1.0
        return sorted(rng.uniform(lo, hi, size=m).tolist())

    k0 = int(rng.integers(len(lp)))
    # one circuit, one branch: in order, exact and perturbed
    us = branch_u(n, 0 if rng.random() < 0.5 else 1)
    out.append(("one-branch-exact-ordered", [(k0, u) for u in us], False, True))
    out.append(("one-branch-perturbed-ordered", [(k0, u) for u in us], True, True))
    out.append(("one-branch-reversed-ordered", [(k0, u) for u in us[::-1]], False, True))
    perm = rng.permutation(n)
    out.append(("one-branch-shuffled-ordered", [(k0, us[i]) for i in perm], True, True))
    if len(lp) == 2:  # two circuits
        m = n // 2
        us2 = branch_u(n - m, 0)
        out.append(("two-circuits-exact", [(0, u) for u in us[:m]] + [(1, u) for u in us2], False, False))
        out.append(("two-circuits-perturbed-ordered", [(1, u) for u in us2] + [(0, u) for u in us[:m]],
                    True, True))
    if rock:
        ua, ub = branch_u(n - 2, 0), branch_u(2, 1)
        out.append(("two-branches-exact-ordered", [(k0, u) for u in ua + ub], False, True))
        out.append(("two-branches-perturbed", [(k0, u) for u in ub + ua], True, False))
        eps = float(rng.choice(NEAR_DEAD))
        # near the dead point u = 0: both sides of it (two branches), or one side (one branch)
        out.append(("near-dead-point-two-branches", [(k0, eps), (k0, 0.25), (k0, 1.0 - eps)], False, True))
        out.append(("near-dead-point-one-branch", [(k0, 0.5 - eps), (k0, 0.3), (k0, eps), (k0, 0.1)],
                    False, False))
        out.append(("at-dead-point-one-branch", [(k0, 0.5), (k0, 0.2), (k0, 0.35), (k0, 0.0)], False, True))
        out.append(("at-dead-point-two-branches", [(k0, 0.0), (k0, 0.2), (k0, 0.7)], False, False))
    else:
        out.append(("full-turn-perturbed", [(k0, u) for u in branch_u(n, 0)], True, False))
    return out


def build() -> list[dict]:
    rng = np.random.default_rng(SEED)
    cases = []
    for kind in TYPES:
        for _ in range(FOURBARS_PER_TYPE):
            fb = random_fourbar(rng, kind)
            for name, lu, perturb, ordered in scenarios(fb, rng):
                case = make_case(fb, kind, name, lu, rng, perturb, ordered)
                if case is not None:
                    cases.append(case)
    return cases


def main() -> None:
    cases = build()
    path = os.path.join(os.path.dirname(__file__), "data", "defect_corpus.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    doc = {
        "description": "Defect regression corpus (see tests/make_defect_corpus.py): four-bars, target "
        "poses (radians) and labels from the construction: per-target circuit (loop index of "
        "pipeline.fourbar.loops), branches ([0], [1] or [0, 1] at a dead point), loop parameter u, and "
        "the expected circuit/branch/order defects.",
        "seed": SEED,
        "cases": cases,
    }
    with open(path, "w") as fh:
        json.dump(doc, fh, separators=(",", ":"))
        fh.write("\n")
    from collections import Counter

    print(len(cases), "cases", dict(Counter(c["grashof"] for c in cases)))
    print(dict(Counter((c["expected"]["circuit"], c["expected"]["branch"], c["expected"]["order"])
                       for c in cases)))


if __name__ == "__main__":
    main()
