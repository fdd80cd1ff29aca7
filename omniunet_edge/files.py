"""Reading and writing files without trusting them: the one place that does either.

* :func:`read_regular` reads a regular file of at most ``cap`` bytes. The file is opened
  with ``O_NONBLOCK`` and checked with ``fstat`` before anything is read, so a FIFO, a
  device (a symlink to ``/dev/zero``) or a directory is refused at once and never blocks;
  never more than ``cap + 1`` bytes are read.
* :func:`open_regular` is its first half, for a reader that streams (a checkpoint).
* :func:`write_atomic` writes to a temporary file beside the target and renames it into
  place: a failure leaves no partial file and an older file of that name untouched, and
  SIGINT/SIGTERM are held off while it runs, so an interruption never leaves its ``.tmp``.
* :func:`signals_deferred` holds SIGINT and SIGTERM off for a block (a write and the record
  that lists it), so that a signal lands before or after it, never inside;
  :func:`deferring` makes a handler that cooperates with it (the CLIs' :func:`~omniunet_edge.cli.common.entry`).

Failures are :class:`FileRefused`, whose ``reason`` completes a sentence about the file
("does not exist", "is not a regular file (a FIFO)", ...); each caller turns it into its
own error type with its own subject ("rgb file x.png", "calibration rig.json").
"""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import stat
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO


class FileRefused(Exception):
    """A file that cannot be used, and why (``reason``: a phrase after the file's name)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def file_kind(mode: int) -> str:
    """What a non-regular file is, for a message."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a plain file"


def open_regular(path: str | Path) -> tuple[int, os.stat_result]:
    """A non-blocking read descriptor of the regular file ``path`` and its ``fstat``; the
    caller closes it.

    Raises:
        FileRefused: missing, unreadable, or not a regular file.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise FileRefused("is a dangling symbolic link" if os.path.islink(path) else "does not exist") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise FileRefused("is a symbolic link loop") from None
        raise FileRefused(f"cannot be opened: {exc.strerror or exc}") from None
    except ValueError as exc:  # a NUL byte in the name
        raise FileRefused(f"cannot be opened: {exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileRefused(f"is not a regular file ({file_kind(st.st_mode)})")
    except BaseException:
        os.close(fd)
        raise
    return fd, st


def read_regular(path: str | Path, cap: int, *, allow_empty: bool = False) -> bytes:
    """The contents of the regular file ``path``, at most ``cap`` bytes.

    Raises:
        FileRefused: missing, not a regular file, larger than ``cap``, empty (unless
            ``allow_empty``) or unreadable.
    """
    fd, st = open_regular(path)
    try:
        if st.st_size > cap:
            raise FileRefused(f"is {st.st_size} bytes; at most {cap} are read")
        chunks, size = [], 0
        while size <= cap:
            chunk = os.read(fd, cap + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise FileRefused(f"cannot be read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if size > cap:
        raise FileRefused(f"is more than {cap} bytes; at most {cap} are read")
    if size == 0 and not allow_empty:
        raise FileRefused("is empty")
    return b"".join(chunks)


#: The signals :func:`signals_deferred` holds off: Ctrl-C and ``kill``/systemd's stop.
DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class _Held:
    """The state of :func:`signals_deferred` blocks under a :func:`deferring` handler."""

    depth = 0
    caught: list[int] = []


def deferring(handler: Callable[[int, object], None]) -> Callable[[int, object], None]:
    """A SIGINT/SIGTERM handler that runs ``handler(signum, frame)`` at once, except inside a
    :func:`signals_deferred` block: then the signal is kept and ``handler`` runs as the
    (outermost) block ends. Installed for the whole run, it makes those blocks exact: nothing
    is swapped in or out around them, so no signal can slip between two handlers."""

    def on_signal(signum: int, frame) -> None:
        if _Held.depth:
            _Held.caught.append(signum)
            return
        _Held.caught.clear()
        handler(signum, frame)

    on_signal.deferring = True  # type: ignore[attr-defined]
    return on_signal


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM off while the block runs; the first that arrived is handled
    as it ends (its handler raising KeyboardInterrupt there, after the block). For a write and
    the bookkeeping that names it (a map and its summary record), so that whatever stops the
    run sees both or neither, and no temporary file is left behind.

    Under :func:`deferring` handlers (the CLIs) the block only counts; otherwise its own
    handlers are put in for the block and the previous ones back after it (a signal to a
    previous ``SIG_DFL`` is sent again then). Outside the main thread, where Python runs no
    signal handler, it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in DEFERRED_SIGNALS}
    if all(getattr(h, "deferring", False) for h in previous.values()):
        _Held.depth += 1
        try:
            yield
        finally:
            _Held.depth -= 1
            if not _Held.depth and _Held.caught:
                signum = _Held.caught[0]
                handler = signal.getsignal(signum)
                if callable(handler):
                    handler(signum, None)
        return
    caught: list[int] = []

    def hold(signum: int, _frame) -> None:
        caught.append(signum)

    try:
        for s, h in previous.items():
            if h not in (signal.SIG_IGN, None):  # None: a handler not set from Python; left alone
                signal.signal(s, hold)
        yield
    finally:
        for s, h in previous.items():
            if h is not None:
                signal.signal(s, h)
        if caught:
            h = previous[caught[0]]
            if callable(h):
                h(caught[0], None)
            elif h == signal.SIG_DFL:
                os.kill(os.getpid(), caught[0])


def write_atomic(path: str | Path, data: bytes | str | Callable[[BinaryIO], None]) -> Path:
    """Write ``data`` (bytes, text, or a function that writes into the open file) to a
    temporary file beside ``path`` with the mode a plain ``open()`` would give, then rename
    it over ``path``; SIGINT and SIGTERM wait until it is done (:func:`signals_deferred`), so
    an interruption leaves the old file or the new one and no temporary file.

    Raises:
        FileRefused: the folder does not exist, ``path`` is a folder, or the write failed.
    """
    with signals_deferred():
        return _write_atomic(Path(path), data)


def _write_atomic(path: Path, data: bytes | str | Callable[[BinaryIO], None]) -> Path:
    if not path.parent.is_dir():
        raise FileRefused(f"cannot be written: folder {path.parent} does not exist")
    if path.is_dir():
        raise FileRefused("cannot be written: it is a folder")
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise FileRefused(f"cannot be written: {exc.strerror or exc}") from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    return path


def entry_problem(path: str | Path) -> str | None:
    """Why ``path`` is no regular file, without opening it: None for a regular file (or a
    link to one), else a phrase after its name: "does not exist", "is a dangling symbolic
    link", "is a symbolic link loop", "is not a regular file (a FIFO)", ..."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "is a dangling symbolic link" if os.path.islink(path) else "does not exist"
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "is a symbolic link loop"
        return f"cannot be examined: {exc.strerror or exc}"
    except ValueError as exc:  # a NUL byte in the name
        return f"cannot be examined: {exc}"
    return None if stat.S_ISREG(st.st_mode) else f"is not a regular file ({file_kind(st.st_mode)})"


def check_regular(path: str | Path) -> None:
    """Refuse anything but a regular file (or a link to one), without opening it.

    Raises:
        FileRefused: as :func:`entry_problem` says.
    """
    problem = entry_problem(path)
    if problem is not None:
        raise FileRefused(problem)


def within(path: str | Path, root: str | Path) -> bool:
    """Whether ``path`` resolves (links followed as far as they exist) to ``root`` or into it."""
    p, r = Path(os.path.realpath(path)), Path(os.path.realpath(root))
    return p == r or r in p.parents


def check_output_place(path: str | Path, what: str = "folder") -> None:
    """Refuse an output ``path`` (an existing folder written into, or a ``what`` still to be
    made, its missing parents made with it) that cannot be written: a dangling link in its
    place, a parent that is a file, or a folder (``path`` itself, else its nearest existing
    ancestor) that refuses a new entry. The last is
    tried for real (an empty temporary folder made and removed there), so a read-only mount
    or missing permission is found before any slow work, whoever runs it.

    Raises:
        FileRefused: why, as a phrase after the path.
    """
    path = Path(path)
    if os.path.islink(path) and not path.exists():
        raise FileRefused(f"{entry_problem(path)} (to {os.readlink(path)}); remove it or name another {what}")
    ancestor = path if path.is_dir() else path.parent
    while not (ancestor.exists() or ancestor.is_symlink()):
        if ancestor == ancestor.parent:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise FileRefused(f"cannot be made: {ancestor} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".omniunet-probe.", dir=ancestor))
    except OSError as exc:
        raise FileRefused(f"cannot be made: folder {ancestor} is not writable ({exc.strerror or exc})") from None
