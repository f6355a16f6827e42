"""The one strict JSON writer (:func:`pipeline.report.dumps`): every JSON the package writes goes
through it, and nothing it writes holds a NaN or Infinity token."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from pipeline.recording import dumps as mcap_dumps
from pipeline.recording import metadata_value
from pipeline.report import dumps, write_json

PACKAGE = Path(__file__).resolve().parent.parent / "pipeline"


def strict_loads(text: str):
    def reject(name: str):
        raise ValueError(f"non-strict JSON token {name}")

    return json.loads(text, parse_constant=reject)


def test_non_finite_numbers_become_null_everywhere():
    obj = {"a": float("nan"), "b": [1.0, float("inf"), -float("inf")], "c": np.array([[np.nan, 2.0]]),
           "d": np.float32("nan"), "e": {"f": (np.inf,)}, 3: "int key"}
    back = strict_loads(dumps(obj))
    assert back == {"a": None, "b": [1.0, None, None], "c": [[None, 2.0]], "d": None, "e": {"f": [None]},
                    "3": "int key"}
    assert strict_loads(dumps(obj, compact=True)) == back
    assert " " not in dumps([1, 2], compact=True)
    assert strict_loads(mcap_dumps({"x": np.nan}).decode()) == {"x": None}
    assert strict_loads(metadata_value({"gap": np.array([np.inf])})) == {"gap": [None]}


def test_write_json_is_strict(tmp_path):
    p = tmp_path / "x.json"
    write_json(p, {"v": [np.nan, 1.5], "name": "Größe"})
    assert strict_loads(p.read_text(encoding="utf-8")) == {"v": [None, 1.5], "name": "Größe"}


_json_leaf = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5))
_json_like = st.recursive(_json_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=4), inner, max_size=4)), max_leaves=20)


@given(_json_like)
def test_any_value_is_written_strictly_and_finite_values_survive(obj):
    back = strict_loads(dumps(obj))

    def same(a, b):  # a: written, b: read back
        if isinstance(a, float):
            return (b is None) if not math.isfinite(a) else b == a
        if isinstance(a, dict):
            return set(a) == set(b) and all(same(a[k], b[k]) for k in a)
        if isinstance(a, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return a == b

    assert same(obj, back)


def test_no_module_writes_json_except_through_the_strict_writer():
    """``json.dump``/``json.dumps`` are called in ``pipeline/report.py`` only: everything else goes
    through :func:`pipeline.report.dumps` / :func:`pipeline.report.write_json`. (The fuzzing writes
    *inputs*, NaN tokens on purpose, never an output; :mod:`pipeline.kernels` writes the record of its
    extension module, below the report's layer.)"""
    def json_calls(tree: ast.AST) -> set[int]:
        return {id(n) for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr in ("dump", "dumps")
                and isinstance(n.value, ast.Name) and n.value.id == "json"}

    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        # (kernels.py: the extension module's record, strings and integers only, written at install)
        if path in (PACKAGE / "report.py", PACKAGE / "bench" / "fuzzing.py", PACKAGE / "kernels.py"):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        in_messages = set()  # json.dumps inside an InputError(...): the text of an error message
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "InputError":
                in_messages |= json_calls(node)
        writes = json_calls(tree) - in_messages
        for node in ast.walk(tree):
            if id(node) in writes:
                offenders.append(f"{path.relative_to(PACKAGE)}:{node.lineno}")
    assert not offenders, offenders
