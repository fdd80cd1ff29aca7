"""Helpers for the service tests: a real ``omniunet-serve`` process, raw socket exchanges,
hand-built ``.npz`` payloads (hostile ones included) and /proc readings."""

from __future__ import annotations

import functools
import io
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from omniunet_edge.serve import protocol

#: The bound of every wait for something that must happen (ready, exited, stopped): long enough
#: for a 2-core machine with other heavy jobs beside it, so only a real hang reaches it.
GENEROUS_S = 600.0

HERE = Path(__file__).parent
#: Runs omniunet-serve with Backend.run blocking while $OMNIUNET_TEST_HANG exists.
HANG_LAUNCHER = HERE / "hang_serve.py"


class Service:
    """One ``omniunet-serve`` process on ``sock``, its output in ``log_path``."""

    _count = 0

    def __init__(self, tmp: Path, model: Path, rig: Path, *extra: str, sock: Path | None = None,
                 env: dict | None = None, launcher: Path | None = None) -> None:
        Service._count += 1
        self.sock = Path(sock or tmp / "s.sock")
        self.lock = self.sock.with_name(self.sock.name + ".lock")
        self.log_path = tmp / f"serve-{Service._count}.log"
        head = [sys.executable, str(launcher)] if launcher else [sys.executable, "-m", "omniunet_edge.cli.serve"]
        self.cmd = [*head, "--model", str(model), "--device", "cpu", "--calibration", str(rig),
                    "--socket", str(self.sock), *extra]
        base = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        base.update(env or {})
        with open(self.log_path, "w") as out:
            self.proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT, env=base)
        self.pid = self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text()

    def wait_ready(self, timeout: float = GENEROUS_S) -> Service:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if "listening on" in self.log():
                return self
            if self.proc.poll() is not None:
                raise AssertionError(f"omniunet-serve exited {self.proc.returncode}: {self.log()}")
            time.sleep(0.02)
        raise AssertionError(f"omniunet-serve not ready in {timeout} s: {self.log()}")

    def wait_exit(self, timeout: float = GENEROUS_S) -> int:
        return self.proc.wait(timeout)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = GENEROUS_S) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)

    def status(self, key: str) -> int:
        """A number from /proc/PID/status (``Threads``, ``VmRSS`` in kB, ``VmHWM``)."""
        return proc_status(self.pid, key)


def proc_status(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


# -- the wire -------------------------------------------------------------------------


def frame(arrays: dict) -> bytes:
    """A whole request: length prefix and the ``.npz`` of ``arrays``."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return prefixed(buf.getvalue())


def prefixed(payload: bytes) -> bytes:
    return struct.pack(">Q", len(payload)) + payload


def connect(sock: Path, timeout: float = 30) -> socket.socket:
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.settimeout(timeout)
    c.connect(str(sock))
    return c


def exchange(sock: Path, data: bytes, timeout: float = 30) -> dict:
    """Send raw bytes, return the reply's arrays; a refused send still reads the reply."""
    with connect(sock, timeout) as c:
        try:
            c.sendall(data)
        except (BrokenPipeError, ConnectionResetError):
            pass
        return protocol.recv_message(c, limit=1 << 31)


def meta(reply: dict) -> dict:
    return json.loads(bytes(reply["meta"]).decode())


def error(reply: dict) -> str:
    return meta(reply)["error"]


def closed_by_peer(c: socket.socket, timeout: float) -> bool:
    """True once the server hung up (after any reply it sent)."""
    c.settimeout(timeout)
    try:
        while True:
            chunk = c.recv(65536)
            if not chunk:
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except TimeoutError:
        return False


# -- hand-built .npy / .zip -----------------------------------------------------------


def npy_header(shape, descr: str = "<f8", version: tuple[int, int] = (1, 0)) -> bytes:
    """An .npy header declaring ``shape`` of ``descr``, with no data after it."""
    d = repr({"descr": descr, "fortran_order": False, "shape": tuple(shape)}).encode()
    if version == (1, 0):
        pad = 64 - (10 + len(d) + 1) % 64
        return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(d) + pad + 1) + d + b" " * pad + b"\n"
    pad = 64 - (12 + len(d) + 1) % 64
    return b"\x93NUMPY" + bytes(version) + struct.pack("<I", len(d) + pad + 1) + d + b" " * pad + b"\n"


def zipped(members: list[tuple[str, bytes]], method: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return buf.getvalue()


def npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@functools.lru_cache(maxsize=4)
def zip_bomb(inflated: int = 250 * 2**20, header: bool = True) -> bytes:
    """One deflated ``rgb.npy`` that inflates to ``inflated`` bytes of zeros (after a valid
    .npy header unless ``header`` is false); about 1/1000 of that on the wire."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf, \
            zf.open("rgb.npy", "w", force_zip64=True) as f:
        if header:
            f.write(npy_header((inflated,), "|u1"))
        block = bytes(2**20)
        for _ in range(inflated // len(block)):
            f.write(block)
    return buf.getvalue()


def wait_for(predicate, timeout: float, every: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(every)
    return predicate()
