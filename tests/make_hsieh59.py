"""Generate the built-in task ``pipeline/tasks/hsieh2017-59.json`` from the literature transcription.

Run ``python tests/make_hsieh59.py SOURCE.json`` with the transcription of the Hsieh (2017)
"linkage-defined open motion" (the shared literature file ``hsieh2017_linkage_defined_open_motion.json``).

Its conventions (the four-bar-rs ``MFourBar`` parameters ``p1x, p1y, a, l1 … l5, g, e``): ground
pivots ``A0 = (p1x, p1y)``, ``B0 = A0 + l1 e^{ia}``; crank pin ``A = A0 + l2 e^{i(a + t)}`` for the
input angle t; ``B`` the intersection of the circles (A, l3) and (B0, l4) of the assembly ``c1``
(B on the left of A→B0); the pose is the coupler point ``P = A + l5 e^{i(g + φ)}``, ``φ = arg(B − A)``,
at the angle ``θ = e + φ`` (radians). The 59 poses are t = −π/2 + kπ/60, k = 1 … 59 (four-bar-rs'
``pose_zipped(res = 60)`` over [−π/2, π/2), the toggle sample at −π/2 dropped).

The file lists the poses and the linkage (``target_linkage_physical``) rounded to six decimals, so
together they agree only to about 5e-7. Here both are recomputed from the parameters in double
precision; the script checks that the recomputed poses agree with the listed ones to their rounding
and the recomputed linkage with the listed one, and that the linkage passes through the recomputed
poses to ``EXACT`` (closest poses, :func:`pipeline.closest.closest_poses`).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from pipeline.closest import closest_poses  # noqa: E402
from pipeline.fourbar import FourBar  # noqa: E402
from pipeline.task import task_from_json  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "pipeline", "tasks", "hsieh2017-59.json")
#: The file's six-decimal rounding, with a margin.
ROUNDING = 6e-7
#: The recomputed linkage must pass through the recomputed poses to this (metric distance).
EXACT = 1e-12


def motion(p: dict[str, float]) -> tuple[np.ndarray, FourBar]:
    A0 = complex(p["p1x"], p["p1y"])
    B0 = A0 + p["l1"] * np.exp(1j * p["a"])
    t = -np.pi / 2 + np.arange(1, 60) * np.pi / 60
    A = A0 + p["l2"] * np.exp(1j * (p["a"] + t))
    v = B0 - A
    e = np.abs(v)
    x = (p["l3"] ** 2 - p["l4"] ** 2 + e * e) / (2 * e)
    B = A + v / e * (x + 1j * np.sqrt(p["l3"] ** 2 - x * x))  # c1: B on the left of A→B0
    phi = np.angle(B - A)
    P = A + p["l5"] * np.exp(1j * (p["g"] + phi))
    poses = np.stack([P.real, P.imag, p["e"] + phi], axis=1)
    a = -p["l5"] * np.exp(1j * (p["g"] - p["e"]))  # A − P in the coupler frame
    b = p["l3"] * np.exp(-1j * p["e"]) + a
    fb = FourBar(ground=np.array([[A0.real, A0.imag], [B0.real, B0.imag]]),
                 coupler=np.array([[a.real, a.imag], [b.real, b.imag]]), crank=p["l2"], follower=p["l4"])
    return poses, fb


def main(source: str) -> None:
    with open(source, encoding="utf-8") as fh:
        src = json.load(fh)
    assert src["angle_unit"] == "rad"
    poses, fb = motion(src["target_linkage_four_bar_rs_params"])
    listed = np.array(src["poses"], dtype=float)
    dpos = np.max(np.abs(poses[:, :2] - listed[:, :2]))
    dang = np.max(np.abs(np.angle(np.exp(1j * (poses[:, 2] - listed[:, 2])))))
    assert dpos <= ROUNDING and dang <= ROUNDING, (dpos, dang)
    phys = src["target_linkage_physical"]
    listed_fb = np.array([*phys["A0"], *phys["B0"], *phys["a_moving"], *phys["b_moving"],
                          phys["crank_A0A"], phys["rocker_B0B"]])
    mine = np.array([*fb.ground.ravel(), *fb.coupler.ravel(), fb.crank, fb.follower])
    assert np.max(np.abs(mine - listed_fb)) <= ROUNDING, np.max(np.abs(mine - listed_fb))
    doc = {
        "name": "hsieh2017-59",
        "source": (
            "C.-Y. Hsieh (2017), Synthesis of Four-Bar Linkage for Path Generation and Motion Generation "
            "Using Fourier Descriptor, Master's thesis, National Taiwan University: the linkage-defined "
            "open motion as transcribed in the four-bar-rs project (test-mfb/hsieh2.open.ron); 59 poses "
            "of that linkage at input angles -pi/2 + k pi/60, k = 1..59, recomputed in double precision "
            "from its parameters (p1 = (-2, -3), a = 0.2, l1..l5 = 5, 12, 4, 9, 6, g = 2.6, "
            "e = 0.1411398); they agree with the six-decimal poses of the transcription to "
            f"{max(dpos, dang):.1e} (tests/make_hsieh59.py)"),
        "units": "dimensionless",
        "angle_unit": "rad",
        "ordered": True,
        "poses": poses.tolist(),
        "published_solution": {
            "note": "the generating linkage (exact: it passes through every pose); crank = the input link "
                    "at ground[0] (l2 = 12), follower l4 = 9, ground l1 = 5, coupler l3 = 4",
            **fb.to_json(),
        },
        "penalties": {"transmission": {"min_deg": 20}},
        "notes": "An exact task on real geometry: the published solution has zero error.",
    }
    task = task_from_json(doc)
    d = closest_poses(fb, task.poses, task.metric).distance
    assert np.max(d) <= EXACT, np.max(d)
    with open(OUT, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
    print(f"wrote {os.path.normpath(OUT)}: {len(poses)} poses, listed poses within {max(dpos, dang):.2e}, "
          f"linkage within {np.max(np.abs(mine - listed_fb)):.2e} of the listed one, max closest distance "
          f"{np.max(d):.2e}")


if __name__ == "__main__":
    main(sys.argv[1])
