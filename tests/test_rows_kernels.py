"""The compiled rows of the evolution (eq. (3)) and of the penalties (eq. (5)) against the batched-numpy
implementation they replaced: its values on random four-bars of every Grashof type, random targets and
random metrics, stored in tests/data/rows_golden.json by tests/make_rows_golden.py."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pipeline.closest import ClosestPoses
from pipeline.evolution import normal_rows
from pipeline.fourbar import FourBar
from pipeline.metric import Metric
from pipeline.penalties import PenaltySettings, following_quantities, penalty_rows

#: Agreement asked for, relative to the largest entry of each array: rounding only.
AGREE = 1e-12
#: For what comes from the central differences of pipeline.penalties.following_quantities (the
#: gradients, and through them every penalty row): the step is 1e-6 of the four-bar's size, so one
#: unit of rounding in a chart function (2.2e-16) moves a difference quotient by about 2e-10 of its
#: size, and numpy's own array arctan2 and complex abs (SIMD versions, by CPU) differ from the C
#: library's in the last bit: the numpy implementation itself gives values this far apart on two
#: machines. Observed: 4e-9 for the gradients, 1e-8 for b (a distance over a gradient's norm).
AGREE_FD = 1e-7

with open(os.path.join(os.path.dirname(__file__), "data", "rows_golden.json"), encoding="utf-8") as fh:
    GOLDEN = json.load(fh)
CASES = GOLDEN["cases"]


def _case(c: dict) -> tuple[FourBar, np.ndarray, Metric, ClosestPoses]:
    cl = c["closest"]
    closest = ClosestPoses(np.array(cl["pose"]), np.array(cl["crank_angle"]), np.array(cl["sigma"]),
                           np.array(cl["circuit"]), np.array(cl["distance"]))
    return (FourBar.from_params(c["params"]), np.array(c["targets"]),
            Metric.from_points(np.array(c["points"]), np.array(c["weights"])), closest)


def _close(got: np.ndarray, want: np.ndarray) -> float:
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape
    if want.size == 0:
        return 0.0
    assert np.array_equal(np.isfinite(got), np.isfinite(want))
    fin = np.isfinite(want)
    scale = max(float(np.max(np.abs(want[fin]))) if np.any(fin) else 0.0, 1e-300)
    return float(np.max(np.abs(got[fin] - want[fin]), initial=0.0)) / scale


@pytest.mark.parametrize("k", range(len(CASES)))
def test_pose_rows_agree_with_the_numpy_implementation(k):
    fb, q, metric, cl = _case(CASES[k])
    A, b, Q = normal_rows(fb, cl.pose, q, metric)
    want = CASES[k]["rows"]
    assert _close(A, want["A"]) < AGREE
    assert _close(b, want["b"]) < AGREE
    assert _close(Q, want["Q"]) < AGREE


@pytest.mark.parametrize("k", range(len(CASES)))
def test_following_quantities_agree_with_the_numpy_implementation(k):
    fb, _, metric, cl = _case(CASES[k])
    want = CASES[k]["following"]
    got = following_quantities(fb, cl, np.array(want["idx"], dtype=int), metric)
    for g, name, tol in zip(got, ("mu", "dmu", "sa", "dsa"), (AGREE, AGREE_FD, AGREE, AGREE_FD),
                            strict=True):
        assert _close(g, np.array(want[name]).reshape(np.shape(g))) < tol, name


@pytest.mark.parametrize("settings", ["default_run", "wide"])
@pytest.mark.parametrize("k", range(len(CASES)))
def test_penalty_rows_agree_with_the_numpy_implementation(k, settings):
    fb, _, metric, cl = _case(CASES[k])
    want = CASES[k]["penalties"][settings]
    rows = penalty_rows(fb, cl, PenaltySettings.from_json(GOLDEN[settings]), GOLDEN["scale"], metric=metric)
    assert rows.names == want["names"]
    assert _close(rows.A, np.array(want["A"]).reshape(-1, 10)) < AGREE_FD
    assert _close(rows.b, np.array(want["b"])) < AGREE_FD


@pytest.mark.parametrize("k", range(len(CASES)))
def test_folding_rows_agree_to_rounding(k):
    """The folding rows have no finite differences in them: rounding only."""
    fb, _, metric, cl = _case(CASES[k])
    want = CASES[k]["penalties"]["wide"]
    rows = penalty_rows(fb, cl, PenaltySettings.from_json({"folding": GOLDEN["wide"]["folding"]}),
                        GOLDEN["scale"], metric=metric)
    sel = [i for i, n in enumerate(want["names"]) if n.startswith("folding")]
    assert rows.names == [want["names"][i] for i in sel]
    assert _close(rows.A, np.array(want["A"]).reshape(-1, 10)[sel]) < AGREE
    assert _close(rows.b, np.array(want["b"])[sel]) < AGREE
