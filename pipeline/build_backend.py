"""The project's build backend: setuptools', with the numerical kernels compiled at install.

The synthesis' numba kernels take seconds of compiling on their first call and are cached on disk
(``pipeline/__pycache__``); numba keys that cache on the source's content, the numba version and the
CPU, not on the file's path or time. So the kernels can be compiled once when the package is built:

* an editable install (``pip install -e .``) compiles them into the source tree it runs from;
* a wheel built here carries them in ``pipeline/__pycache__`` (a machine with another CPU or numba
  ignores them and compiles on its first run).

From that cache the step then builds the extension module of :mod:`pipeline.kernels` (numba's
ahead-of-time compiler; it needs a C compiler): a run that imports it needs neither numba's import nor
its cache (0.75 s of numba's start; a whole run takes about 0.3 s less). Where that part fails the
cache alone serves.

The build environment holds the same numba, numpy and scipy that pip resolves for the install (the
``requires`` of ``pyproject.toml``), so the first ``fourbar run`` after an install loads the kernels
instead of compiling them. Where that fails (no numba in a ``--no-build-isolation`` build, another
numba version installed, a read-only tree) the build goes on and the first run compiles them, as it
says on stderr. ``FOURBAR_NO_PRECOMPILE=1`` skips the step.

pip finds this module through ``backend-path`` in ``pyproject.toml``; it is not imported by the package.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

# pip put this folder (``backend-path``) first on the path to import this module; left there, the
# package's modules would hide the standard library's of the same name (``html``) from setuptools
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

from setuptools import build_meta as _setuptools  # noqa: E402 (after the path is mended)
from setuptools.build_meta import (  # noqa: F401, E402 (the hooks this backend leaves to setuptools)
    build_sdist,
    get_requires_for_build_editable,
    get_requires_for_build_sdist,
    get_requires_for_build_wheel,
    prepare_metadata_for_build_editable,
    prepare_metadata_for_build_wheel,
)

#: What the child process runs (with numba's JIT): every kernel compiled (or found current) in the
#: tree's numba cache, then the extension module of :mod:`pipeline.kernels` built from them
#: (:func:`pipeline.compiled.build_ahead_of_time`); exit status
#: 3 (the reason on stderr) when only that second step failed.
_COMPILE = """
import sys
from pipeline import compiled
compiled.warm_up()
try:
    compiled.build_ahead_of_time()
except Exception as e:
    print(f"{type(e).__name__}: {e}", file=sys.stderr)
    sys.exit(3)
"""


def build_editable(wheel_directory: str, config_settings: dict | None = None,
                   metadata_directory: str | None = None) -> str:
    """setuptools' editable wheel, after the kernels are compiled into the source tree."""
    compile_kernels(os.getcwd())
    return _setuptools.build_editable(wheel_directory, config_settings, metadata_directory)


def build_wheel(wheel_directory: str, config_settings: dict | None = None,
                metadata_directory: str | None = None) -> str:
    """setuptools' wheel, with the kernels compiled into ``pipeline/__pycache__`` (package data)."""
    compile_kernels(os.getcwd())
    return _setuptools.build_wheel(wheel_directory, config_settings, metadata_directory)


def compile_kernels(root: str) -> bool:
    """Compile the kernels of the package under ``root`` into its cache, in a child process of this
    interpreter; whether that worked. A failure is reported on stderr and does not stop the build."""
    if os.environ.get("FOURBAR_NO_PRECOMPILE"):
        return False
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    env.pop("NUMBA_CACHE_DIR", None)  # the tree's own cache, where the installed package looks
    env["FOURBAR_KERNELS"] = "jit"  # (the extension module is built from numba's kernels)
    t0 = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-c", _COMPILE], cwd=root, env=env, stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as err:
        print(f"fourbar build: kernels not compiled ({err}); the first run compiles them", file=sys.stderr)
        return False
    last = (done.stderr.strip().splitlines() or ["no message"])[-1]
    if done.returncode == 3:
        print(f"fourbar build: kernels compiled for numba's cache in {time.perf_counter() - t0:.1f} s, "
              f"not ahead of time ({last}); runs load them from the cache", file=sys.stderr)
        return True
    if done.returncode != 0:
        print(f"fourbar build: kernels not compiled ({last}); the first run compiles them", file=sys.stderr)
        return False
    print(f"fourbar build: kernels compiled in {time.perf_counter() - t0:.1f} s (numba's cache, and ahead "
          "of time)", file=sys.stderr)
    return True
