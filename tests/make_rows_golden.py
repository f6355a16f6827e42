"""Writes tests/data/rows_golden.json: the evolution's rows (eq. (3)) and the penalty rows (eq. (5)) of
random four-bars, computed by the batched-numpy implementation that the compiled kernels replaced
(commit d6c9c67 of pipeline/evolution.py and pipeline/penalties.py). tests/test_rows_kernels.py checks
the kernels against it. Run from the repository root at that commit: ``python tests/make_rows_golden.py``.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from fourbars import TYPES, random_fourbar  # noqa: E402

from pipeline.closest import closest_poses  # noqa: E402
from pipeline.evolution import normal_rows  # noqa: E402
from pipeline.fourbar import configuration, loops  # noqa: E402
from pipeline.metric import Metric  # noqa: E402
from pipeline.penalties import PenaltySettings, following_quantities, penalty_rows  # noqa: E402

#: Settings whose zones are wide, so that every group has active rows on most random four-bars.
WIDE = {"folding": {"offset": 0.3}, "transmission": {"min_deg": 50.0, "offset_deg": 30.0},
        "crank": {"offset": 0.5}, "branch": {"offset": 0.9},
        "lengths": {"min": 0.8, "max": {"coupler": 2.0, "follower": 2.5}, "offset": 0.5}}
DEFAULT_RUN = {"folding": True, "branch": True, "transmission": {"enabled": True, "min_deg": 30.0}}
PER_TYPE = 4
TARGETS = 9


def main() -> None:
    rng = np.random.default_rng(20261216)
    cases = []
    for kind in TYPES:
        for _ in range(PER_TYPE):
            fb = random_fourbar(rng, kind)
            lp = loops(fb)
            u = rng.uniform(0, 1, TARGETS)
            which = rng.integers(0, len(lp), TARGETS)
            phi = np.empty(TARGETS)
            sig = np.empty(TARGETS)
            for j in range(TARGETS):
                phi[j], sig[j] = lp[which[j]].crank(u[j])
            on = configuration(fb, phi, sig).pose
            q = on + rng.normal(scale=[0.05 * fb.size, 0.05 * fb.size, 0.1], size=on.shape)
            metric = Metric.from_points(rng.normal(scale=0.3, size=(4, 2)), rng.uniform(0.5, 2.0, 4))
            cl = closest_poses(fb, q, metric)
            A, b, Q = normal_rows(fb, cl.pose, q, metric)
            idx = np.nonzero(np.isfinite(cl.crank_angle))[0]
            mu, dmu, sa, dsa = following_quantities(fb, cl, idx, metric)
            pens = {}
            for name, opts in (("default_run", DEFAULT_RUN), ("wide", WIDE)):
                pr = penalty_rows(fb, cl, PenaltySettings.from_json(opts), 1.7, metric=metric)
                pens[name] = {"A": pr.A.tolist(), "b": pr.b.tolist(), "names": pr.names}
            cases.append({
                "kind": str(kind), "params": fb.params.tolist(), "targets": q.tolist(),
                "points": metric.points.tolist(), "weights": metric.weights.tolist(),
                "closest": {"pose": cl.pose.tolist(), "crank_angle": cl.crank_angle.tolist(),
                            "sigma": cl.sigma.tolist(), "circuit": cl.circuit.tolist(),
                            "distance": cl.distance.tolist()},
                "rows": {"A": A.tolist(), "b": b.tolist(), "Q": Q.tolist()},
                "following": {"idx": idx.tolist(), "mu": mu.tolist(), "dmu": dmu.tolist(),
                              "sa": sa.tolist(), "dsa": dsa.tolist()},
                "penalties": pens,
            })
    path = os.path.join(os.path.dirname(__file__), "data", "rows_golden.json")
    with open(path, "w", encoding="utf-8") as fh:
        json.dump({"wide": WIDE, "default_run": DEFAULT_RUN, "scale": 1.7, "cases": cases}, fh)
    print(f"wrote {len(cases)} cases to {path}")


if __name__ == "__main__":
    main()
