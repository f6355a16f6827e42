"""Random four-bars of a chosen Grashof type, for the tests (not a test module)."""

from __future__ import annotations

import numpy as np

from pipeline.fourbar import FourBar, Grashof, grashof, loops

#: The link of the shortest length for each Grashof type (lengths keyed ground, crank, coupler, follower).
SHORTEST = {
    Grashof.CRANK_ROCKER: "crank",
    Grashof.DOUBLE_CRANK: "ground",
    Grashof.DOUBLE_ROCKER: "coupler",
    Grashof.ROCKER_CRANK: "follower",
}
TYPES = (*SHORTEST, Grashof.NON_GRASHOF)


def place(rng: np.random.Generator, g: float, r1: float, h: float, r2: float) -> FourBar:
    """A four-bar with the given link lengths, randomly placed and with a random coupler frame."""
    A0 = rng.normal(size=2)
    ga = rng.uniform(-np.pi, np.pi)
    B0 = A0 + g * np.array([np.cos(ga), np.sin(ga)])
    a = rng.normal(size=2)
    ca = rng.uniform(-np.pi, np.pi)
    b = a + h * np.array([np.cos(ca), np.sin(ca)])
    return FourBar(np.array([A0, B0]), np.array([a, b]), r1, r2)


def random_fourbar(rng: np.random.Generator, kind: Grashof, margin: float = 0.05) -> FourBar:
    """A random four-bar of Grashof type ``kind`` whose Grashof margin is at least ``margin`` of its
    total length (so it is clearly not a change point)."""
    names = ("ground", "crank", "coupler", "follower")
    while True:
        lens = dict(zip(names, rng.uniform(0.3, 3.0, 4), strict=True))
        if kind != Grashof.NON_GRASHOF:
            short = SHORTEST[kind]
            others = [k for k in names if k != short]
            lens[short] = min(lens[k] for k in others) * rng.uniform(0.1, 0.95)
        fb = place(rng, lens["ground"], lens["crank"], lens["coupler"], lens["follower"])
        v = sorted(fb.lengths.values())
        if abs((v[1] + v[2]) - (v[0] + v[3])) < margin * sum(v):
            continue
        if grashof(fb) == kind and loops(fb):
            return fb
