"""The project's build backend: setuptools', with the numerical kernels compiled at install.

The synthesis' numba kernels take seconds of compiling on their first call and are cached on disk
(``pipeline/__pycache__``); numba keys that cache on the source's content, the numba version and the
CPU, not on the file's path or time. So the kernels can be compiled once when the package is built:

* an editable install (``pip install -e .``) compiles them into the source tree it runs from;
* a wheel built here carries them in ``pipeline/__pycache__`` (a machine with another CPU or numba
  ignores them and compiles on its first run).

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

from setuptools import build_meta as _setuptools
from setuptools.build_meta import (  # noqa: F401 (the hooks this backend leaves to setuptools)
    build_sdist,
    get_requires_for_build_editable,
    get_requires_for_build_sdist,
    get_requires_for_build_wheel,
    prepare_metadata_for_build_editable,
    prepare_metadata_for_build_wheel,
)

#: What the child process runs: every kernel compiled (or found current) in the tree's cache.
_COMPILE = "from pipeline.compiled import warm_up; warm_up()"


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
    t0 = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-c", _COMPILE], cwd=root, env=env, stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as err:
        print(f"fourbar build: kernels not compiled ({err}); the first run compiles them", file=sys.stderr)
        return False
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        print(f"fourbar build: kernels not compiled ({last}); the first run compiles them", file=sys.stderr)
        return False
    print(f"fourbar build: kernels compiled in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return True
