"""Imported by the fork server of the local worker processes when they cannot be forked from the main
process (:func:`pipeline.compiled.prepare_workers`): loads the compiled kernels (and the modules every
start imports) once there, so every worker forked from it starts with them loaded."""

from __future__ import annotations

from .compiled import import_worker_modules, warm_up

try:
    warm_up()
    import_worker_modules()
except Exception:  # noqa: BLE001 - a worker that has to load the kernels itself still works
    pass
