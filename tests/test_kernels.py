"""The kernels compiled ahead of time (pipeline.kernels): used only where they are current, the same
bytes as numba's JIT, and safe against arguments they were not compiled for."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig

import numpy as np
import pytest

from pipeline import compiled, drivable, kernels

HERE = os.path.dirname(os.path.abspath(__file__))

needs_module = pytest.mark.skipif(not kernels.ahead_of_time(),
                                  reason="this process runs numba's JIT (no current extension module)")

#: Every kernel called from Python on random inputs of the package's own making: the closest poses
#: (global and on drivable arcs) of random four-bars, and the rows, end rows and penalty rows at them.
SAME_BYTES = """
import hashlib, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from pipeline import closest, drivable, evolution, kernels, penalties
from pipeline.fourbar import FourBar
from pipeline.metric import Metric
from pipeline.se2 import to_affine
from test_fourbar import TYPES, random_fourbar

rng = np.random.default_rng(5)
h = hashlib.sha256()
settings = penalties.PenaltySettings.from_json({
    "folding": {"offset": 0.5}, "transmission": {"min_deg": 60.0, "offset_deg": 25.0},
    "crank": {"offset": 0.5}, "branch": {"offset": 0.9}, "lengths": {"min": 0.5, "offset": 0.5}})
for k in range(24):
    fb = random_fourbar(rng, TYPES[k % len(TYPES)])
    m = Metric.from_points(rng.normal(size=(3, 2)))
    q = rng.normal(size=(6, 3))
    cl = closest.closest_poses(fb, q, m)
    h.update(cl.pose.tobytes() + cl.distance.tobytes())
    for ordered in (False, True):
        ac = drivable.arc_closest(fb, q, m, 0.3, ordered)
        if ac is not None:
            h.update(ac.closest.pose.tobytes() + np.float64(ac.cost).tobytes())
    h.update(np.asarray(evolution.normal_rows(fb, cl.pose, q, m)[0]).tobytes())
    rows = penalties.penalty_rows(fb, cl, settings, 1.0, metric=m)
    h.update(np.asarray(rows.A).tobytes() + np.asarray(rows.b).tobytes())
    X = to_affine(cl.pose)
    A, b, finite = evolution.end_rows(fb, X, ["min"] * len(X), m.coords(X), m.L, np.linalg.inv(m.L).T, 0.5)
    h.update(A.tobytes() + b.tobytes() + bytes([finite]))
print(kernels.ahead_of_time(), h.hexdigest())
"""


def _same_bytes(env: dict[str, str]) -> list[str]:
    p = subprocess.run([sys.executable, "-c", SAME_BYTES, HERE], env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout.split()


@needs_module
def test_the_extension_module_gives_the_bytes_of_numbas_jit():
    aot, aot_hash = _same_bytes(dict(os.environ))
    jit, jit_hash = _same_bytes({**os.environ, "FOURBAR_KERNELS": "jit"})
    assert (aot, jit) == ("True", "False")
    assert aot_hash == jit_hash


@pytest.mark.skipif(not shutil.which((sysconfig.get_config_var("CC") or "cc").split()[0]),
                    reason="no C compiler: the install builds no extension module")
def test_the_install_built_the_extension_module():
    """The README's install (an editable one) compiled the kernels ahead of time, and this process
    uses them (unless told not to)."""
    if os.environ.get(kernels.ENV, "").lower() == "jit":
        pytest.skip(f"{kernels.ENV}=jit")
    path = os.path.join(kernels._HERE, kernels.RECORD)
    assert os.path.exists(path), "the install built no extension module"
    with open(path, encoding="utf-8") as fh:
        if json.load(fh).get("sources") != kernels.fingerprint()["sources"]:
            pytest.skip("the kernels' sources changed since the install (pip install -e . builds it anew)")
    assert kernels.ahead_of_time(), "the extension module is out of date or does not load: reinstall"
    assert compiled.cached() and compiled.compiled_signatures() == 0


@needs_module
def test_the_module_is_used_only_where_its_record_matches(monkeypatch, tmp_path):
    """The package's record and module copied elsewhere load (the control); any change to the record,
    or another module beside it, does not."""
    here = kernels._HERE
    with open(os.path.join(here, kernels.RECORD), encoding="utf-8") as fh:
        record = json.load(fh)
    shutil.copy(os.path.join(here, record["file"]), tmp_path / record["file"])
    monkeypatch.setattr(kernels, "_HERE", str(tmp_path))
    assert kernels._load() is None, "no record"

    def load(rec: dict) -> object:
        (tmp_path / kernels.RECORD).write_text(json.dumps(rec))
        return kernels._load()

    assert load(record) is not None, "the control: the same record and module"
    name = next(iter(record["signatures"]))
    for change in ({"sources": "0" * 64}, {"numpy": "0.0"}, {"python": "3.0.0"}, {"cpu": "another"},
                   {"file": "x.so"}, {"module_sha256": "0" * 64}, {"signatures": None},
                   {"signatures": {**record["signatures"], "closest__nothing": []}},
                   {"signatures": {k: v for k, v in record["signatures"].items() if k != name}},
                   {"signatures": {**record["signatures"], name: [{"dtype": "float16"}]}},
                   {"signatures": {**record["signatures"], name: "float64"}}):
        assert load({**record, **change}) is None, change
    (tmp_path / kernels.RECORD).write_text("{not json")
    assert kernels._load() is None
    assert load(record) is not None
    with open(tmp_path / record["file"], "ab") as fh:  # another module than the record's
        fh.write(b"\0")
    assert kernels._load() is None
    monkeypatch.setenv(kernels.ENV, "jit")
    assert kernels._load() is None


def test_a_build_refuses_sources_edited_while_it_compiled(monkeypatch, tmp_path):
    class Compiler:  # (numba's pycc.CC, as far as write_module uses it)
        output_dir = ""

        def compile(self):
            with open(os.path.join(self.output_dir, kernels._file()), "wb"):
                pass

    monkeypatch.setattr(kernels, "_imported_sources", "0" * 64)
    with pytest.raises(RuntimeError, match="changed while they were compiled"):
        kernels.write_module(Compiler(), str(tmp_path), {})
    assert not list(tmp_path.iterdir()), "nothing written"


def test_the_fingerprint_follows_the_kernels_sources(monkeypatch, tmp_path):
    for name in kernels.SOURCES:
        shutil.copy(os.path.join(kernels._HERE, name), tmp_path / name)
    monkeypatch.setattr(kernels, "_HERE", str(tmp_path))
    before = kernels.fingerprint()
    assert before == kernels.fingerprint()
    (tmp_path / "fourbar.py").write_text((tmp_path / "fourbar.py").read_text() + "\n")
    assert kernels.fingerprint()["sources"] != before["sources"]


def test_the_sources_are_every_package_module_a_kernel_module_imports():
    import ast

    pkg = kernels._HERE
    todo, seen = ["closest.py", "drivable.py", "evolution.py", "penalties.py"], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        tree = ast.parse(open(os.path.join(pkg, name), encoding="utf-8").read())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                todo.append(node.module.split(".")[0] + ".py")
    assert seen <= set(kernels.SOURCES), sorted(seen - set(kernels.SOURCES))


@needs_module
def test_arguments_the_module_was_not_compiled_for_are_converted_or_refused():
    s = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.8, 0.3, 0.3, 0.9])
    out = np.zeros((8, 6))
    n = drivable._arcs_kernel(s, 0.5, out)
    expected = out.copy()
    strided = np.zeros(20)
    strided[::2] = s
    frozen = s.copy()
    frozen.setflags(write=False)
    for params in (strided[::2], frozen, s.tolist()):  # inputs: read as contiguous float64 copies
        out[:] = 0.0
        assert drivable._arcs_kernel(params, 0.5, out) == n and np.array_equal(out, expected)
    out[:] = 0.0
    assert drivable._arcs_kernel(s, np.float64(0.5), out) == n and np.array_equal(out, expected)
    one = np.zeros((8, 6))
    assert drivable._arcs_kernel(s, 1, out) == drivable._arcs_kernel(s, 1.0, one)
    assert np.array_equal(out, one)
    for bad_out in (np.zeros((6, 8)).T, np.zeros((8, 6), dtype=np.float32), np.zeros(48)):
        with pytest.raises(TypeError, match="_arcs_kernel: argument 2 must be a C-contiguous writeable"):
            drivable._arcs_kernel(s, 0.5, bad_out)
    # a read-only array where the kernel may write: refused (numba would refuse a kernel that writes it;
    # written in place, memory that must not change would), however it was made
    frozen_out = np.zeros((8, 6))
    frozen_out.setflags(write=False)
    over_bytes = np.frombuffer(bytes(8 * 48)).reshape(8, 6)
    for out in (frozen_out, over_bytes, np.zeros((8, 6), dtype=np.int64)):
        with pytest.raises(TypeError, match="writeable"):
            drivable._arcs_kernel(s, 0.5, out)
    assert not over_bytes.any()
    # an array that went through a pickle (a dtype equal to the signature's, not the same object)
    import pickle

    from pipeline import evolution

    fb, X, Yq, L, Linv_T = _rows_inputs()
    expected = evolution._rows(fb, X, Yq, L, Linv_T)
    again = evolution._rows(fb, *(pickle.loads(pickle.dumps(a)) for a in (X, Yq, L, Linv_T)))
    assert all(np.array_equal(a, b) for a, b in zip(again, expected, strict=True))


def _rows_inputs():
    from pipeline.closest import closest_poses
    from pipeline.metric import Metric
    from pipeline.se2 import to_affine

    fb = compiled._FOURBAR
    m = Metric.from_points(np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.2]]))
    X = to_affine(closest_poses(fb, compiled._TARGETS, m).pose)
    return fb, X, m.coords(to_affine(compiled._TARGETS)), m.L.copy(), np.linalg.inv(m.L).T.copy()


def test_a_kernel_only_kernels_call_still_runs_from_python():
    """Ahead of time, ``_sq_dist`` lives inside the module's functions: a call from Python compiles it."""
    from pipeline.drivable import _sq_dist

    assert callable(_sq_dist)
    assert getattr(_sq_dist, "__name__", "") == "_sq_dist"


@needs_module
def test_a_kernel_outside_the_module_that_calls_another_compiles_from_python():
    """``_refine_one`` calls ``_sq_dist``: both stand-ins, numba gets their dispatchers."""
    from pipeline.drivable import _refine_one, _sq_dist

    assert hasattr(_refine_one, "dispatcher") and hasattr(_sq_dist, "dispatcher")
    assert "_sq_dist" in _refine_one.py_func.__code__.co_names
    frame = (0j, 1 + 0j, 0.3 + 0.1j, 0.7 + 0.2j, 0.3, 0.9, 1.0, 0.1, 0.2 + 0.1j, 1.0)
    target = (0.4 + 0.5j, 0.8 + 0.6j)
    phi, f = _refine_one(*frame, *target, 0.5, 0.0, 3.0, 30)
    assert 0.0 <= phi <= 3.0 and np.isfinite(f)
    assert f == _sq_dist(*frame, phi, *target)[0] <= _sq_dist(*frame, 0.5, *target)[0]
    assert _refine_one.dispatcher() is _refine_one.dispatcher()
