"""One owner per socket: :class:`SocketClaim` takes an ``flock`` on ``SOCKET.lock`` (holding
the owner's pid) and probes the socket before the model loads, so a second
``omniunet-serve`` on the path of a live one is refused and a stale socket is replaced."""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import socket
import stat
from pathlib import Path

from ..errors import ServiceError

log = logging.getLogger(__name__)

#: Longest path a Unix socket address takes (sun_path is 108 bytes with its NUL).
_SUN_PATH_MAX = 107


class SocketClaim:
    """Exclusive ownership of a socket path: an ``flock`` on ``PATH.lock`` (holding this
    process's pid) and a connect probe of ``PATH``.

    Raises:
        ServiceError: the socket directory is missing, the path is too long, the lock is
            held by another process, a server answers at ``PATH``, or ``PATH`` is not a
            socket. Each message names the path.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._fd: int | None = None
        self._ino: tuple[int, int] | None = None
        parent = self.path.parent
        if not parent.is_dir():
            raise ServiceError(f"socket directory {parent} does not exist (socket {self.path})"
                               if not parent.exists() else f"{parent} is not a directory (socket {self.path})")
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            raise ServiceError(f"socket path {self.path} is {len(os.fsencode(self.path))} bytes,"
                               f" over the {_SUN_PATH_MAX}-byte limit of a Unix socket")
        self._lock()
        try:
            self._probe()
        except BaseException:
            self.release()
            raise

    def _lock(self) -> None:
        for _ in range(10):
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o660)
            except OSError as exc:
                raise ServiceError(f"cannot open lock file {self.lock_path}: {exc.strerror or exc}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = _read_pid(fd)
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    who = f"pid {holder}" if holder else "another process"
                    raise ServiceError(f"{self.path} is in use: another omniunet-serve ({who}) holds"
                                       f" {self.lock_path}") from None
                raise ServiceError(f"cannot lock {self.lock_path}: {exc.strerror or exc}") from None
            try:  # the file we locked must still be the one at the path (a releaser unlinks it)
                same = os.stat(self.lock_path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                self._fd = fd
                return
            os.close(fd)
        raise ServiceError(f"cannot lock {self.lock_path}: it keeps being replaced")

    def _probe(self) -> bool:
        """True when a stale socket is at the path, False when nothing is.

        Raises:
            ServiceError: a server answers there, or the path is not a socket.
        """
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return False
        except OSError as exc:
            raise ServiceError(f"cannot inspect {self.path}: {exc.strerror or exc}") from None
        if not stat.S_ISSOCK(st.st_mode):
            raise ServiceError(f"{self.path} exists and is not a socket; not replacing it")
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.setblocking(False)
            err = s.connect_ex(str(self.path))
        if err in (0, errno.EAGAIN, errno.EWOULDBLOCK, errno.EINPROGRESS):
            raise ServiceError(f"{self.path} is live: a server answers there without holding {self.lock_path};"
                               " refusing to take it over")
        if err == errno.ENOENT:
            return False
        if err == errno.ECONNREFUSED:
            return True
        raise ServiceError(f"cannot probe {self.path}: {os.strerror(err)}")

    def bind(self, backlog: int) -> socket.socket:
        """The listening socket at the path (a stale socket there is replaced).

        Raises:
            ServiceError: the path cannot be bound (its reason and the path).
        """
        if self._fd is None:
            raise ServiceError(f"the claim on {self.path} was released")
        if self._probe():
            log.info("replacing the stale socket %s", self.path)
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(self.path))
            st = os.lstat(self.path)
            self._ino = (st.st_dev, st.st_ino)
            os.chmod(self.path, 0o660)
            sock.listen(backlog)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            self.remove_socket()
            raise ServiceError(f"cannot listen on {self.path}: {exc.strerror or exc}") from None
        return sock

    def remove_socket(self) -> None:
        """Unlink the socket this claim bound (only that one)."""
        if self._ino is None:
            return
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._ino:
                self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            log.warning("cannot remove %s: %s", self.path, exc)
        self._ino = None

    def release(self) -> None:
        """Remove the socket and the lock file, and drop the lock. Safe to call again."""
        self.remove_socket()
        if self._fd is None:
            return
        try:
            if os.stat(self.lock_path, follow_symlinks=False).st_ino == os.fstat(self._fd).st_ino:
                os.unlink(self.lock_path)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


# -- one request -------------------------------------------------------------------------
