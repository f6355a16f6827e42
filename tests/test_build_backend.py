"""The build backend compiles the kernels at install: a run of the package it built loads them from the
cache and compiles nothing; its hooks compile before they build; a failed compile never fails a build."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

build_backend = pytest.importorskip("pipeline.build_backend")  # (needs setuptools, as any build does)

ROOT = Path(__file__).resolve().parents[1]


def _env(root: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "FOURBAR_NO_PRECOMPILE")}
    env["PYTHONPATH"] = str(root)
    return env


@pytest.mark.slow
def test_a_run_after_the_build_compiles_nothing(tmp_path, monkeypatch):
    from pipeline.bench.run import _built_copy  # the tree copied without caches, then compiled

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.delenv("FOURBAR_NO_PRECOMPILE", raising=False)
    tree, _, compiled = _built_copy(str(tmp_path / "src"))
    assert compiled
    root = Path(tree)
    assert list((root / "pipeline" / "__pycache__").glob("*.nbi")), "the cache is in the tree"
    # numba's JIT (as where the extension module is stale): it loads every kernel from the copy's cache
    env = {**_env(root), "NUMBA_DEBUG_CACHE": "1", "FOURBAR_KERNELS": "jit"}
    p = subprocess.run([sys.executable, "-m", "pipeline", "run", "--out", str(tmp_path / "out")],
                       cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert p.returncode in (0, 1), p.stdout[-2000:]
    assert str(root / "pipeline" / "__pycache__") in p.stdout, "the copy's cache was read"
    assert "index loaded" in p.stdout
    assert "data saved" not in p.stdout, [ln for ln in p.stdout.splitlines() if "data saved" in ln]
    assert "compiling the numerical kernels" not in p.stdout
    if not _c_compiler():
        return
    # the extension module: a run of the copy imports neither numba nor its cache
    assert list((root / "pipeline").glob("_kernels_aot*.so"))
    assert (root / "pipeline" / "_kernels_aot.json").exists()
    code = ("import sys; from pipeline import cli, compiled, kernels, runner; compiled.warm_up(print); "
            "print(kernels.ahead_of_time(), 'numba' in sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(root), capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "True False"
    # a change to a kernel's source retires it: numba's JIT again, and the run says it compiles
    (root / "pipeline" / "se2.py").write_text((root / "pipeline" / "se2.py").read_text() + "\n# changed\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(root), capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().endswith("False True")


def _c_compiler() -> bool:
    import shutil
    import sysconfig

    return bool(shutil.which((sysconfig.get_config_var("CC") or "cc").split()[0]))


@pytest.mark.parametrize("hook", ["build_editable", "build_wheel"])
def test_the_build_hooks_compile_first(monkeypatch, tmp_path, hook):
    calls: list[tuple[str, ...]] = []
    monkeypatch.setattr(build_backend, "compile_kernels",
                        lambda root: calls.append(("compile", root)) or True)
    monkeypatch.setattr(build_backend._setuptools, hook, lambda *a, **k: calls.append(("build",)) or "x.whl")
    monkeypatch.chdir(tmp_path)
    assert getattr(build_backend, hook)(str(tmp_path)) == "x.whl"
    assert calls == [("compile", str(tmp_path)), ("build",)]


def test_a_failed_compile_is_reported_and_the_build_goes_on(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("FOURBAR_NO_PRECOMPILE", raising=False)
    broken = tmp_path / "src"
    (broken / "pipeline").mkdir(parents=True)  # first on the child's path, before the installed package
    (broken / "pipeline" / "__init__.py").write_text("raise ImportError('numba is missing')\n")
    assert build_backend.compile_kernels(str(broken)) is False
    err = capsys.readouterr().err
    assert err.startswith("fourbar build: kernels not compiled (ImportError: numba is missing)")
    assert "the first run compiles them" in err
    assert len(err.strip().splitlines()) == 1


def test_the_step_can_be_skipped(monkeypatch):
    monkeypatch.setenv("FOURBAR_NO_PRECOMPILE", "1")
    monkeypatch.setattr(build_backend.subprocess, "run", lambda *a, **k: pytest.fail("compiled"))
    assert build_backend.compile_kernels(str(ROOT)) is False


def test_the_backend_leaves_the_standard_library_visible():
    """pip imports the backend with ``pipeline/`` first on the path (``backend-path``), where
    ``html.py`` would hide the standard library's ``html`` from setuptools (an older setuptools failed
    so in a build without isolation)."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import build_backend, html; "
            "print(hasattr(html, 'escape'), sys.argv[1] in sys.path)")
    p = subprocess.run([sys.executable, "-c", code, str(ROOT / "pipeline")], capture_output=True, text=True,
                       cwd=ROOT.parent)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", "False"]
