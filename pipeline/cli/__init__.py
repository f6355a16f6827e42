"""The ``fourbar`` command: the only layer that prints or exits.

Each subcommand lives in its own module here with ``add_parser(subparsers)`` and ``run(args) -> int``.
Bad input (:class:`pipeline.InputError`) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

from ..errors import InputError

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = ("run", "check", "inspect", "batch", "view", "exact", "bench")


class _Parser(argparse.ArgumentParser):
    """argparse's parser (its subcommands' too), whose errors are one line, as every bad input is
    here: the message and where to read more instead of the usage block above it."""

    #: The subcommands' parsers by name (on the top parser; :func:`main` sends their stray
    #: arguments to them, so that the message points at their own help).
    commands: dict[str, argparse.ArgumentParser]

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="fourbar",
        description="Optimal four-bar motion synthesis by evolution, verified by a MuJoCo simulation.",
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"fourbar {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            continue
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
    parser.commands = dict(sub.choices)
    return parser




#: MuJoCo's OpenGL backend, unless the user chose one: no command renders with it, and importing
#: ``mujoco`` with one (GLFW) starts a Python process to query the library's version (about 50 ms),
#: which an interrupt can catch reading its input (a traceback of its own on stderr).
MUJOCO_GL = "disable"


#: Signals that end a command the way Ctrl-C does (its clean-up: no temporary folder left, the
#: worker processes shut down), with the exit status ``128 + signal``.
TERMINATING = (signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """A :data:`TERMINATING` signal, raised where the program is, so that every clean-up of an
    interrupt runs for it too."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


#: The terminating signal that ended the command, if one did (:func:`terminated_by`).
_terminated_by: int | None = None


def _terminate(signum: int, _frame: Any) -> None:
    global _terminated_by
    _terminated_by = signum
    raise Terminated(signum)


def _reset_in_child() -> None:
    """In a process forked from the command's (a worker, the figures' process): SIGTERM and SIGHUP end
    it at once again where this module turned them into interrupts, so that a pool's ``terminate`` and
    a kill do what they say; a signal that was ignored (``nohup``) stays ignored."""
    for s in TERMINATING:
        if signal.getsignal(s) is _terminate:
            signal.signal(s, signal.SIG_DFL)


def terminated_by() -> int | None:
    """The signal (SIGTERM, SIGHUP) that ended the command, None if none did: for a command that turns
    an interrupt into a result of its own (``fourbar batch`` still writes its summary) and must still
    exit with ``128 + signal``."""
    return _terminated_by


@contextmanager
def _terminating_as_interrupts() -> Iterator[None]:
    """:data:`TERMINATING` signals raise :class:`Terminated` while the command runs (in the main
    thread only, where Python runs signal handlers; processes forked meanwhile reset them)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    global _terminated_by
    _terminated_by = None
    # a child forked at any moment (a worker before its initializer runs) resets them, before the
    # signals held over a fork are let in (registered once)
    from ..executors import reset_in_children

    reset_in_children(_reset_in_child)
    # a signal the caller ignores (``nohup`` sets SIGHUP so) stays ignored, here and in the children
    previous = {s: signal.signal(s, _terminate) for s in TERMINATING if signal.getsignal(s) is signal.SIG_DFL}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _one_line(text: str) -> str:
    """An error message on one line: line breaks in it (a file name may hold one) written as ``\n``."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", MUJOCO_GL)
    try:
        parser = build_parser()  # (the commands' modules: most of the imports)
    except KeyboardInterrupt:
        print("fourbar: interrupted", file=sys.stderr)
        return 130
    args, stray = parser.parse_known_args(argv)
    if stray:  # (argparse would name the top parser, whose help does not list the command's options)
        where = getattr(parser, "commands", {}).get(getattr(args, "command", None) or "", parser)
        where.error(f"unrecognized arguments: {' '.join(stray)}")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        with _terminating_as_interrupts():
            return int(args._run(args) or 0)
    except InputError as e:
        print(f"fourbar {args.command}: error: {_one_line(str(e))}", file=sys.stderr)
        return 2
    except Terminated as e:
        print(f"fourbar {args.command}: terminated ({e})", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print(f"fourbar {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as e:  # what no check could foresee (a disk that fills, a file that vanishes)
        from ..paths import about_storage

        if not about_storage(e):  # a fault of the program: its traceback
            raise
        where = f": {e.filename}" if e.filename else ""
        print(f"fourbar {args.command}: error: {_one_line(f'{e.strerror or e}{where}')}", file=sys.stderr)
        return 2


def entry() -> NoReturn:
    """The ``fourbar`` command (and ``python -m pipeline``): :func:`main`, then the exit without the
    interpreter's teardown. Once the streams are flushed and the exit handlers have run (worker
    processes and their semaphores cleaned up, as at a normal exit), what is left is freeing the
    modules one by one (numba, matplotlib, MuJoCo: about a quarter of a second), which the operating
    system does at once."""
    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (BrokenPipeError, OSError):  # a reader that went away: nothing more to tell it
            pass
    atexit._run_exitfuncs()
    os._exit(code)


if __name__ == "__main__":
    entry()
