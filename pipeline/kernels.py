"""The numerical kernels: compiled ahead of time at install, or by numba's JIT where that module is
missing or out of date.

Every kernel of the synthesis is a numba function (``@kernel``, in :mod:`pipeline.closest`,
:mod:`pipeline.drivable`, :mod:`pipeline.evolution` and :mod:`pipeline.penalties`). The install
(``pipeline/build_backend.py``) compiles them twice:

* into numba's on-disk cache, which a process loads in about half a second (numba's import and
  its typing registries are most of that, whatever the kernels), and
* into an extension module, ``pipeline/_kernels_aot`` (numba's ahead-of-time compiler,
  :mod:`numba.pycc`, for this machine's CPU where the record can tell CPUs apart, on Linux, else for
  the architecture's generic one), which imports in a millisecond without numba: the kernels called
  from Python (:data:`pipeline.compiled.KERNELS`) are its functions, each with the one
  signature the package calls it with, and the kernels they call are compiled into them.

A process uses the extension module when its record (``_kernels_aot.json``) matches the sources of
the kernels (:data:`SOURCES`, by content), numpy's version and this CPU; otherwise, or with
``FOURBAR_KERNELS=jit`` in the environment, every kernel is numba's ``njit(cache=True,
error_model="numpy")`` as before. Both give the same bytes (the same LLVM, the same flags: the module's
functions call the kernels compiled with these options). In the extension's place a kernel that only
other kernels call (``_sq_dist``, say) stays a Python function until it is called from Python, where
numba compiles it then.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import operator
import os
import platform
import sys
import sysconfig
import tempfile
from collections.abc import Callable
from types import FunctionType
from typing import Any

import numpy as np

#: numba's options for every kernel.
OPTIONS: dict[str, Any] = {"cache": True, "error_model": "numpy"}
#: The extension module's name in this package, and its record beside it.
MODULE = "_kernels_aot"
RECORD = MODULE + ".json"
#: The package's files the kernels are compiled from: the modules that define kernels and the package
#: modules they import (a kernel may read their constants). A change to any of them retires the
#: extension module until the next install.
SOURCES = ("kernels.py", "closest.py", "drivable.py", "evolution.py", "penalties.py", "circuits.py",
           "errors.py", "fourbar.py", "metric.py", "se2.py")
#: ``FOURBAR_KERNELS=jit``: numba's JIT even where the extension module is current.
ENV = "FOURBAR_KERNELS"
#: The argument types the record (and :func:`_guarded`'s checks) know: scalars, each with the Python
#: conversion it gets, and the element types of arrays.
_SCALARS = {"float64": "float", "int64": "index", "bool": "bool", "complex128": "complex"}
_ARRAY_DTYPES = ("float64", "int64")

_HERE = os.path.dirname(os.path.abspath(__file__))
_aot: Any = None  # the extension module, once looked for (False: not used in this process)


def kernel(fn: Callable[..., Any]) -> Any:
    """A numerical kernel (module doc): the extension module's function of that name, or, for a kernel
    that only other kernels call, a stand-in that numba compiles on a call from Python; numba's
    ``njit`` with :data:`OPTIONS` where the extension module is not used."""
    module = ahead_of_time_module()
    if module is None:
        from numba import njit

        return njit(**OPTIONS)(fn)
    name = export_name(fn)
    compiled = getattr(module, name, None)
    if compiled is None:
        return _Deferred(fn)
    return _guarded(fn, compiled, _RECORD["signatures"][name])


class _Deferred:
    """A kernel outside the extension module while it is in use: numba compiles it on its first call
    from Python (the extension's functions contain their own compiled copy)."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.py_func = fn
        self._jitted: Any = None
        self.__name__ = fn.__name__
        self.__doc__ = fn.__doc__

    def __call__(self, *args: Any) -> Any:
        return self.dispatcher()(*args)

    def dispatcher(self) -> Any:
        """numba's dispatcher of this kernel, made on first use: a copy of the function whose globals
        give numba the dispatchers of the other deferred kernels it calls (numba cannot call this
        stand-in). Not cached on disk (a copy's globals are not its module's)."""
        if self._jitted is None:
            from numba import njit

            fn = self.py_func
            env = dict(fn.__globals__)
            copy = FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
            self._jitted = njit(**{**OPTIONS, "cache": False})(copy)
            for key, value in env.items():  # (numba reads them when it compiles, on the first call)
                if isinstance(value, _Deferred):
                    env[key] = value.dispatcher()
        return self._jitted


def _guarded(fn: Callable[..., Any], compiled: Callable[..., Any], spec: list[Any]) -> Callable[..., Any]:
    """``compiled`` (an extension module's function, which trusts its arguments' types: a strided
    array where it expects a contiguous one is read wrong) behind a check of each argument against its
    signature ``spec``: an input array of another layout or type is converted (as numba would have
    compiled another signature for it), a scalar converted to its type, and an array the kernel may
    write that does not match (or is read-only) is refused with TypeError."""
    lines: list[str] = []
    env: dict[str, Any] = {"compiled": compiled, "ndarray": np.ndarray, "convert": _convert, "spec": spec}
    for i, t in enumerate(spec):
        a = f"a{i}"
        if isinstance(t, dict):
            env[f"dt{i}"] = np.dtype(t["dtype"])
            test = f"type({a}) is ndarray and {a}.dtype is dt{i} and {a}.ndim == {t['ndim']}"
            if t["layout"] == "C":
                test += f" and {a}.flags.c_contiguous"
            if not t["readonly"]:
                test += f" and {a}.flags.writeable"
            lines.append(f"    if not ({test}):\n        {a} = convert({a}, spec[{i}], {fn.__name__!r}, {i})")
        else:
            scalar = _SCALARS[t]
            env["index"] = operator.index
            lines.append(f"    if type({a}) is not {'int' if scalar == 'index' else scalar}:\n"
                         f"        {a} = {scalar}({a})")
    args = ", ".join(f"a{i}" for i in range(len(spec)))
    code = f"def {fn.__name__}({args}):\n" + "\n".join(lines) + f"\n    return compiled({args})\n"
    exec(code, env)  # noqa: S102 - a check per argument, generated from the module's record
    guarded: Any = env[fn.__name__]
    guarded.__doc__, guarded.__module__, guarded.__qualname__ = fn.__doc__, fn.__module__, fn.__qualname__
    guarded.py_func = fn
    return guarded


def _convert(a: Any, t: dict[str, Any], name: str, i: int) -> Any:
    if (isinstance(a, np.ndarray) and a.dtype == t["dtype"] and a.ndim == t["ndim"] and a.flags.writeable
            and (a.flags.c_contiguous or t["layout"] != "C")):
        return a  # (a dtype equal to the signature's, not the same object: an array from a pickle)
    # an input (read-only in some signature: the kernel cannot write it): it reads a contiguous copy of
    # the type. Any other array may be an output: written in a copy, the caller would never see it (a
    # read-only one, written in place, would change memory that must not change)
    if t["readonly"]:
        a = np.asarray(a, dtype=t["dtype"])
        if a.ndim == t["ndim"]:
            return np.ascontiguousarray(a) if t["layout"] == "C" else a
    kind = ("C-contiguous " if t["layout"] == "C" else "") + ("writeable " if not t["readonly"] else "")
    raise TypeError(f"kernel {name}: argument {i} must be a {kind}{t['dtype']} array of {t['ndim']} "
                    "dimensions")


def export_name(fn: Callable[..., Any]) -> str:
    """The name of ``fn``'s function in the extension module: ``<module>__<name>``."""
    return f"{fn.__module__.rsplit('.', 1)[-1]}__{fn.__name__}"


def ahead_of_time() -> bool:
    """Whether this process runs the kernels of the extension module (module doc)."""
    return ahead_of_time_module() is not None


def ahead_of_time_module() -> Any:
    """The extension module if it is current and wanted here, else ``None`` (looked for once, as the
    first kernel is defined: the sources' hash then is that of the code this process compiles)."""
    global _aot, _imported_sources
    if _aot is None:
        _imported_sources = _sources_hash()
        _aot = _load() or False
    return _aot or None


_imported_sources = ""  # the hash of :data:`SOURCES` as this process imported them


_RECORD: dict[str, Any] = {}  # the record of the extension module in use


def _load() -> Any:
    if os.environ.get(ENV, "").strip().lower() == "jit":
        return None
    try:
        with open(os.path.join(_HERE, RECORD), encoding="utf-8") as fh:
            record = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("signatures"), dict):
        return None
    expected = {**fingerprint(_imported_sources), "file": _file()}
    if {k: record.get(k) for k in expected} != expected:
        return None
    try:
        with open(os.path.join(_HERE, record["file"]), "rb") as fh:
            if hashlib.sha256(fh.read()).hexdigest() != record.get("module_sha256"):
                return None  # not the module this record was written for
        module = importlib.import_module(f"{__package__}.{MODULE}")
    except (OSError, ImportError):
        return None
    exports = {name for name in dir(module) if not name.startswith("__")}
    if set(record["signatures"]) != exports or not all(map(_valid_spec, record["signatures"].values())):
        return None  # (each of the module's functions gets its argument check from the record)
    _RECORD.update(record)
    return module


def _valid_spec(spec: Any) -> bool:
    """Whether a kernel's argument list in the record is one :func:`_guarded` can check."""
    return isinstance(spec, list) and all(
        t in _SCALARS if isinstance(t, str) else
        isinstance(t, dict) and set(t) == {"dtype", "ndim", "layout", "readonly"}
        and t["dtype"] in _ARRAY_DTYPES and type(t["ndim"]) is int and 0 <= t["ndim"] <= 8
        and t["layout"] in ("C", "A") and type(t["readonly"]) is bool
        for t in spec)


def _file() -> str:
    """The extension module's file name for this interpreter."""
    return MODULE + (sysconfig.get_config_var("EXT_SUFFIX") or "")


def writeable_type(t: Any) -> Any:
    """A numba argument type with its read-only flag cleared (the module's functions take both)."""
    from numba.core import types

    return t.copy(readonly=False) if isinstance(t, types.Array) else t


def argument_spec(t: Any, readonly: bool) -> Any:
    """An argument type of a kernel's signature as the record holds it (:func:`_guarded`): an array
    ``readonly`` is one the kernel only reads."""
    from numba.core import types

    if isinstance(t, types.Array) and str(t.dtype) in _ARRAY_DTYPES and t.layout in ("C", "A"):
        return {"dtype": str(t.dtype), "ndim": t.ndim, "layout": t.layout, "readonly": readonly}
    if str(t) not in _SCALARS:
        raise RuntimeError(f"an argument of type {t} has no check in pipeline.kernels")
    return str(t)


def fingerprint(sources: str | None = None) -> dict[str, str]:
    """What the extension module was compiled for: the kernels' sources (their hash now, or
    ``sources``), numpy's version, the CPU."""
    return {"sources": sources or _sources_hash(), "numpy": np.__version__, "python": sys.version.split()[0],
            "cpu": _cpu()}


def _sources_hash() -> str:
    digest = hashlib.sha256()
    for name in SOURCES:
        with open(os.path.join(_HERE, name), "rb") as fh:
            digest.update(name.encode() + b"\0" + fh.read() + b"\0")
    return digest.hexdigest()


def cpu_known() -> bool:
    """Whether :func:`fingerprint` tells this CPU's instruction-set extensions from another's (Linux)."""
    return os.path.exists("/proc/cpuinfo")


def _cpu() -> str:
    """This CPU's model and instruction-set extensions (the module is compiled for them)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            lines = {}
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "flags", "Features", "CPU part") and key not in lines:
                    lines[key] = " ".join(value.split())
                if not line.strip() and lines:
                    break
    except OSError:
        lines = {}
    text = "; ".join(f"{k}: {v}" for k, v in sorted(lines.items()))
    return hashlib.sha256(f"{platform.machine()} {platform.processor()} {text}".encode()).hexdigest()


def write_module(cc: Any, directory: str, signatures: dict[str, list[Any]]) -> str:
    """Compile ``cc`` (numba's :class:`numba.pycc.CC` of :data:`MODULE`, its exports added) into
    ``directory`` and write the record beside it (:func:`pipeline.compiled.build_ahead_of_time`); the
    module's file name. Each file appears whole or not at all, the record last (the old one removed
    first), with the hash of the module it describes. The sources must be those this process
    imported: an edit during the build would be recorded for a module compiled from the old code."""
    file = _file()
    with tempfile.TemporaryDirectory(prefix="fourbar-aot-", dir=directory) as tmp:
        cc.output_dir = tmp
        cc.compile()
        ahead_of_time_module()  # (the import-time hash, if no kernel was defined yet)
        if _sources_hash() != _imported_sources:
            raise RuntimeError("the kernels' sources changed while they were compiled")
        with open(os.path.join(tmp, file), "rb") as fh:
            digest = hashlib.sha256(fh.read()).hexdigest()
        record = os.path.join(tmp, RECORD)
        with open(record, "w", encoding="utf-8") as fh:
            json.dump({**fingerprint(_imported_sources), "file": file, "module_sha256": digest,
                       "signatures": signatures}, fh, indent=1)
        try:
            os.remove(os.path.join(directory, RECORD))
        except FileNotFoundError:
            pass
        os.replace(os.path.join(tmp, file), os.path.join(directory, file))
        os.replace(record, os.path.join(directory, RECORD))
    return file


def caller(dispatcher: Any, n: int) -> Callable[..., Any]:
    """A function of ``n`` arguments that calls ``dispatcher``: what the extension module exports, so
    that the kernel inside keeps :data:`OPTIONS` (pycc would compile the kernel's own Python function
    with its default error model)."""
    args = ", ".join(f"a{i}" for i in range(n))
    namespace: dict[str, Any] = {"kernel": dispatcher}
    exec(f"def call({args}):\n    return kernel({args})\n", namespace)  # noqa: S102 - generated arity
    return namespace["call"]
