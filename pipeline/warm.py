"""Imported by the fork server of the local worker processes when they cannot be forked from the main
process (:func:`pipeline.compiled.prepare_workers`): loads the compiled kernels once there, so every
worker forked from it starts with them loaded."""

from __future__ import annotations

from .compiled import warm_up

try:
    warm_up()
except Exception:  # noqa: BLE001 - a worker that has to load the kernels itself still works
    pass
