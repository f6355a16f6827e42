"""The package's layering (STYLE.md): a module imports only from its own layer or lower ones.

Every module of ``pipeline/`` must have a layer in :data:`LAYERS` (a new module is assigned one here).
Imports are read from the source (``ast``), including imports inside functions; the only exception is
the package's ``__init__``, whose lazy imports inside functions are its public facade (e.g.
``pipeline.synthesize``).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "pipeline"

#: Layer of each module (top-level name; ``cli`` and ``bench`` stand for their whole subpackages).
LAYERS: dict[str, int] = {
    # infrastructure: the one exception type; an executor that maps a function over items (no geometry)
    "errors": 0,
    "executors": 0,
    "kernels": 0,
    "paths": 0,
    # geometry: poses as arrays, plain data records of a motion
    "se2": 1,
    "trajectory": 1,
    "metric": 2,
    # the mechanism: assembly, motion, topology; then the closest pose and task files
    "fourbar": 3,
    "closest": 4,
    "task": 4,
    # the package root re-exports the public API of the layers up to here (``from . import __version__``)
    "__init__": 4,
    # defects: circuits, branches, order; penalty rows
    "circuits": 5,
    "drivable": 5,
    "penalties": 5,
    # synthesis: the Gauss-Newton evolution, initial four-bars, multi-start
    "evolution": 6,
    "starts": 6,
    "synthesis": 6,
    "burmester": 6,
    "compiled": 6,
    "warm": 6,
    # physics
    "mjcf": 7,
    "simulate": 7,
    "verify": 7,
    "dynamics": 7,
    # output
    "recording": 8,
    "inspection": 8,
    "report": 8,
    "plots": 8,
    "burmester_plot": 8,
    "animation": 8,
    "html": 8,
    # orchestration
    "runner": 9,
    "batch": 9,
    "experiments": 9,
    # on top: benchmarks and the command line
    "bench": 10,
    "cli": 10,
    "__main__": 10,
    # the build backend (pip loads it outside the package; it runs pipeline.compiled in a child)
    "build_backend": 10,
}


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _key(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _package_parts(path: Path) -> list[str]:
    """The dotted package of a module file, relative to ``pipeline`` (``[]`` for top-level modules)."""
    return list(path.relative_to(PACKAGE).parent.parts)


def _imported_keys(path: Path) -> list[tuple[int, str]]:
    """(line, layer key) of every pipeline module this file imports."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top_level_names = {p.stem for p in PACKAGE.glob("*.py")}
    top_level_names |= {p.name for p in PACKAGE.iterdir() if p.is_dir()}
    lazy_ok = path.name == "__init__.py" and path.parent == PACKAGE
    out = []
    for node in ast.walk(tree):
        if lazy_ok and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for sub in ast.walk(node):
                sub._skip = True  # type: ignore[attr-defined]
        if getattr(node, "_skip", False):
            continue
        targets: list[list[str]] = []
        if isinstance(node, ast.Import):
            targets = [a.name.split(".")[1:] for a in node.names if a.name.split(".")[0] == "pipeline"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package_parts(path)
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "pipeline":
                mod = node.module.split(".")[1:]
            else:
                continue
            if mod:
                targets = [mod]
            else:  # ``from . import x``: x is a module of the package, or a name of its __init__
                targets = [[a.name] if a.name in top_level_names else ["__init__"] for a in node.names]
        for t in targets:
            out.append((node.lineno, t[0] if t else "__init__"))
    return out


def test_every_module_has_a_layer():
    missing = sorted({_key(p) for p in _modules()} - set(LAYERS))
    assert not missing, f"assign these modules a layer in tests/test_layering.py: {missing}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_imports_a_higher_layer(path):
    me = _key(path)
    if me not in LAYERS:
        pytest.fail(f"{me} has no layer (see test_every_module_has_a_layer)")
    bad = [
        f"line {line}: {me} (layer {LAYERS[me]}) imports {other} (layer {LAYERS.get(other, '?')})"
        for line, other in _imported_keys(path)
        if other != me and LAYERS.get(other, 99) > LAYERS[me]
    ]
    assert not bad, "; ".join(bad)


def test_the_checker_sees_relative_and_absolute_imports(tmp_path, monkeypatch):
    """The parser must find the imports it is meant to judge (a checker that finds none passes all)."""
    fake = tmp_path / "pipeline"
    (fake / "cli").mkdir(parents=True)
    (fake / "fourbar.py").write_text("import numpy\nfrom .circuits import x\nfrom pipeline.verify import y\n"
                                     "def f():\n    from . import runner\n")
    (fake / "runner.py").write_text("")
    (fake / "cli" / "run.py").write_text("from ..runner import go\nfrom .. import __version__\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    assert sorted(k for _, k in _imported_keys(fake / "fourbar.py")) == ["circuits", "runner", "verify"]
    assert sorted(k for _, k in _imported_keys(fake / "cli" / "run.py")) == ["__init__", "runner"]
    with pytest.raises(AssertionError, match="imports circuits"):
        test_no_module_imports_a_higher_layer(fake / "fourbar.py")
    monkeypatch.undo()
    keys = dict((k, line) for line, k in _imported_keys(PACKAGE / "closest.py"))
    assert {"fourbar", "metric", "se2"} <= set(keys)
    cli_keys = {k for _, k in _imported_keys(PACKAGE / "cli" / "__init__.py")}
    assert "errors" in cli_keys and "__init__" in cli_keys


def test_import_pipeline_loads_nothing_heavy_and_its_names_load_on_use():
    """``import pipeline`` (and so the start of the ``fourbar`` command, before it handles Ctrl-C)
    imports neither numpy nor anything of the package's; each public name loads on first use."""
    import subprocess
    import sys

    code = ("import sys, pipeline, pipeline.cli; heavy = [m for m in ('numpy', 'pipeline.closest', "
            "'pipeline.fourbar', 'mujoco', 'scipy') if m in sys.modules]; print(heavy); "
            "print(pipeline.FourBar.__module__, pipeline.load_task.__module__, 'numpy' in sys.modules); "
            "print(sorted(set(pipeline.__all__) - set(dir(pipeline))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines() == ["[]", "pipeline.fourbar pipeline.task True", "[]"]


def test_ctrl_c_while_the_commands_load_is_one_line_and_130(monkeypatch, capsys):
    from pipeline import cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["run"]) == 130
    assert capsys.readouterr().err == "fourbar: interrupted\n"
