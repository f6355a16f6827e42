"""Checks that an output path can be written, made before anything is written (bad input, exit 2).

Every option that names an output (``--out DIR``, ``--mjcf FILE``, ``--plot FILE``, ``--recover FILE``,
``--json FILE``) is checked here first, so that a file where a folder should be (``--out F/sub`` with
``F`` a regular file), a missing folder, a folder where a file should be or a folder without write
permission is one :class:`~pipeline.errors.InputError` naming the option, never an ``OSError``
traceback half way through a run. :func:`written_whole` then writes such a file so that it is never
left half-written.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator
from typing import BinaryIO

from .errors import InputError


def nearest_existing(path: str) -> str:
    """``path`` or its nearest ancestor that exists (as any kind of file)."""
    while not os.path.lexists(path):
        up = os.path.dirname(path)
        if up == path:
            break
        path = up
    return path


def output_folder(path: str | os.PathLike[str], field: str) -> str:
    """A folder that may not exist yet and will be made (with its parents): ``path`` must be a folder
    or not exist, and its nearest existing ancestor must be a folder this process can write in.
    Returns ``path`` as a str; raises :class:`InputError` naming ``field``."""
    p = os.fspath(path)
    if not p:
        raise InputError(field, "must name a folder")
    base = nearest_existing(os.path.abspath(p))
    if not os.path.isdir(base):
        what = "exists and is not a folder" if base == os.path.abspath(p) else "is a file, not a folder"
        raise InputError(field, f"cannot make the folder {p}: {base} {what}")
    if not os.access(base, os.W_OK | os.X_OK):
        raise InputError(field, f"cannot write in {base} (permission denied)")
    return p


def make_folder(path: str, field: str, temporary: str | None = None) -> str:
    """Make the folder ``path`` (and its parents) if it is missing; with ``temporary``, then a new
    private folder in it whose name starts so (``tempfile.mkdtemp``), returned instead. What
    :func:`output_folder` could not foresee (``/proc`` or ``/sys``, where root passes the access
    test) raises :class:`InputError` naming ``field``."""
    try:
        os.makedirs(path, exist_ok=True)
        return path if temporary is None else tempfile.mkdtemp(prefix=temporary, dir=path)
    except OSError as e:
        raise InputError(field, f"cannot make a folder in {path}: {e.strerror or e}") from None


def missing_folders(path: str) -> list[str]:
    """The folders of ``path`` (itself and its ancestors) that do not exist yet, deepest first, named
    as :func:`os.makedirs` walks them (``x/../y`` makes ``x`` too; a ``..`` or ``.`` step is no folder
    of its own): what :func:`make_folder` will make, and :func:`remove_empty` removes after a failure."""
    missing = []
    p = os.fspath(path)
    while p and not os.path.exists(p):
        head, tail = os.path.split(p)
        if not tail:
            head, tail = os.path.split(head)
        if tail not in (os.curdir, os.pardir):
            missing.append(p)
        if not head or head == p:
            break
        p = head
    return missing


def remove_empty(folders: list[str]) -> None:
    """Remove each of ``folders`` (deepest first) that is still empty; leave the others and stop at
    the first that is not (a folder something was written into since stays, with its ancestors)."""
    for f in folders:
        try:
            os.rmdir(f)
        except OSError:
            return


def output_file(path: str | os.PathLike[str], field: str) -> str:
    """A file to be written (made or replaced): its folder must exist and be writable, and ``path``
    must not be a folder. Returns ``path`` as a str; raises :class:`InputError` naming ``field``."""
    p = os.fspath(path)
    if not p:
        raise InputError(field, "must name a file")
    if os.path.isdir(p):
        raise InputError(field, f"{p} is a folder; give a file name")
    folder = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(folder):
        base = nearest_existing(folder)
        why = f"{base} is a file, not a folder" if os.path.lexists(base) and not os.path.isdir(base) \
            else f"the folder {folder} does not exist"
        raise InputError(field, f"cannot write {p}: {why}")
    if not os.access(folder, os.W_OK | os.X_OK) or (os.path.exists(p) and not os.access(p, os.W_OK)):
        raise InputError(field, f"cannot write {p} (permission denied)")
    _probe(p, field)
    return p


def same_file(a: str, b: str) -> bool:
    """Whether the paths ``a`` and ``b`` name one file (through links, or as hard links of it): an
    output that would be written over an input."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # (one of them does not exist yet)
        return False


def writable_folder(folder: str, field: str) -> None:
    """:class:`InputError` naming ``field`` unless a new file can be made in the existing ``folder``
    (a file of a name of its own made and removed again)."""
    try:
        fd, path = tempfile.mkstemp(prefix=".fourbar-probe-", dir=folder)
    except OSError as e:
        raise InputError(field, f"cannot make files in {folder}: {e.strerror or e}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(path)


def _probe(path: str, field: str) -> None:
    """What the access test cannot tell (``/proc`` and ``/sys``, where root passes it; a read-only
    mount): the file opened for writing without a change (made and removed again when it did not
    exist; never truncated, never waiting on a FIFO)."""
    existed = os.path.lexists(path)
    flags = os.O_WRONLY | os.O_NONBLOCK | (0 if existed else os.O_CREAT | os.O_EXCL)
    try:
        os.close(os.open(path, flags, 0o666))
    except OSError as e:
        raise InputError(field, f"cannot write {path}: {e.strerror or e}") from None
    if not existed:
        with contextlib.suppress(OSError):
            os.unlink(path)


def write_atomically(path: str | os.PathLike[str], data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` whole or not at all (:func:`written_whole`); raises
    the ``OSError`` of a failed write, ``path`` left as it was."""
    with written_whole(path) as fh:
        fh.write(data.encode("utf-8") if isinstance(data, str) else data)


def current_umask() -> int:
    """The process's umask (read by setting it and back: 0o022 meanwhile, a common one)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: This process's temporary files and folders that are not complete yet: their writers add them as
#: they make them and drop them when they finish or clean up; :func:`remove_temporaries` removes what
#: is left when the process is stopped from outside (a batch's worker, by SIGTERM).
TEMPORARIES: set[str] = set()


def remove_temporaries() -> None:
    """Remove every path of :data:`TEMPORARIES` (folders with what they hold)."""
    for p in list(TEMPORARIES):
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                os.unlink(p)
    TEMPORARIES.clear()


#: The signals :func:`signals_deferred` holds back.
DEFERRED_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Ctrl-C, SIGTERM and SIGHUP held back while a temporary file or folder is made and its name
    taken in charge: a signal then is recorded and raised again (to the handler in place) when the
    block ends, where the caller's clean-up already knows the name. Without it, an interrupt between
    the making and the ``try`` that removes it left the temporary behind (hit by a batch stopped
    just as a task began). In another thread than the main one (where Python runs its handlers and
    only where they can be set) nothing is held. A signal that is ignored stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    previous = {}
    for s in DEFERRED_SIGNALS:
        handler = signal.getsignal(s)
        if handler not in (signal.SIG_IGN, None):
            previous[s] = signal.signal(s, lambda signum, _frame: got.append(signum))
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for s in got:
            signal.raise_signal(s)


#: Tries at a free temporary name beside the file :func:`written_whole` writes (a name is random, so a
#: clash is only another writer's temporary of the same file).
TEMPORARY_TRIES = 100
#: Bytes of the file's name kept in its temporary's name (a name near the system's limit of 255 bytes
#: would not take the prefix and suffix).
TEMPORARY_NAME_BYTES = 120


@contextlib.contextmanager
def written_whole(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A binary file to write ``path`` through, all or nothing: a temporary ``.NAME.*.tmp`` in the
    same folder, flushed, fsynced and renamed to ``path`` only when the block ends without error. On
    any error, a full disk or an interrupt (Ctrl-C, SIGTERM) included, the temporary is removed and
    ``path`` is left as it was.

    A symbolic link is written through (the file it points to is replaced; the link stays). A file
    that exists keeps its permission bits (and its owner, where this process may set it); a new one
    gets those of a file opened normally (``0o666`` less the umask). What is not a regular file (a
    device such as ``/dev/null``, a FIFO) is written in place, as ``open(path, "wb")`` would: renaming
    over it would replace the device or the pipe with a plain file."""
    target = os.path.realpath(os.fspath(path))
    try:
        st: os.stat_result | None = os.stat(target)
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        with open(target, "wb") as fh:
            yield fh
        return
    folder, name = os.path.split(target)
    short = name.encode("utf-8")[:TEMPORARY_NAME_BYTES].decode("utf-8", errors="ignore")
    tmp = ""
    try:
        with signals_deferred():  # (made and named before any interrupt can strike)
            fd, tmp = _temporary(folder, name, short)
            TEMPORARIES.add(tmp)
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if st is not None:
            os.chmod(tmp, stat.S_IMODE(st.st_mode))
            with contextlib.suppress(OSError):  # (only root may give a file away)
                os.chown(tmp, st.st_uid, st.st_gid)
        os.replace(tmp, target)
    except BaseException:
        if tmp:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
    finally:
        TEMPORARIES.discard(tmp)


def _temporary(folder: str, name: str, short: str) -> tuple[int, str]:
    """A new temporary ``.SHORT.*.tmp`` in ``folder``, opened for writing: ``(fd, path)``."""
    for _ in range(TEMPORARY_TRIES):
        tmp = os.path.join(folder, f".{short}.{os.urandom(4).hex()}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name for {name} in {folder}")


#: ``OSError`` numbers that are about the disk, never the program: full, over quota, read-only, broken.
STORAGE_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO})
#: ``OSError`` numbers that are about a path: about the user's paths unless the path is the program's.
PATH_ERRORS = frozenset({errno.EACCES, errno.EPERM, errno.ENOENT, errno.ENAMETOOLONG, errno.ENOTDIR,
                         errno.EISDIR})
_PACKAGE = os.path.dirname(os.path.abspath(__file__))


def about_storage(e: OSError, inside: str | None = None) -> bool:
    """Whether ``e`` is about where the output goes (a full or read-only disk, a path that cannot be
    written) rather than a fault of the program, which must stay a traceback (a template missing from
    the package, say). With ``inside`` (a folder being written), a path error counts only for a path
    in it; without, for any path outside the package."""
    if e.errno in STORAGE_ERRORS:
        return True
    name = e.filename if isinstance(e.filename, str) else ""
    if e.errno not in PATH_ERRORS or not name:
        return False
    p = os.path.abspath(name)
    if inside is not None:
        return p == os.path.abspath(inside) or p.startswith(os.path.abspath(inside) + os.sep)
    return not p.startswith(_PACKAGE + os.sep)
