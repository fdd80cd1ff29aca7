"""serve() in this process, on a real socket and a real Segmenter whose session.run can be
made to hang (the stand-in for a hung TensorRT/CUDA call) or to raise: the watchdog
follows completed inferences, the drain is bounded, handlers never die."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from omniunet_edge.errors import ServiceError
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.serve import client, protocol, server

from ..conftest import SMALL_CALIBRATION
from .service import connect, error, exchange, frame, meta, wait_for

SCENE = synthetic_scene(SMALL_CALIBRATION, seed=5)
FRAME = {"rgb": SCENE.rgb, "depth": SCENE.depth, "thermal": SCENE.thermal}


class Gate:
    """Replaces ``seg.session.run``: calls pass while open, block while closed, and raise
    while ``fail`` is set."""

    def __init__(self, seg: Segmenter) -> None:
        self.real = seg.session.run
        self.open = threading.Event()
        self.open.set()
        self.fail: BaseException | None = None
        self.calls = 0
        seg.session.run = self

    def __call__(self, *args, **kwargs):
        self.calls += 1
        self.open.wait()
        if self.fail is not None:
            raise self.fail
        return self.real(*args, **kwargs)


@pytest.fixture()
def notify(tmp_path, monkeypatch):
    path = tmp_path / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")  # WatchdogSec=1: ping 0.25 s, window 0.5 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    yield s
    s.close()


class Running:
    def __init__(self, seg, sock, **kw) -> None:
        self.sock, self.stop, self.error = sock, threading.Event(), None
        self.t = threading.Thread(target=self._run, args=(seg, sock), kwargs=kw, daemon=True)
        self.t.start()

    def _run(self, seg, sock, **kw) -> None:
        try:
            server.serve(seg, sock, self.stop, **kw)
        except BaseException as exc:  # noqa: BLE001 - asserted by the tests
            self.error = exc

    def wait_listening(self) -> None:
        assert wait_for(lambda: self.sock.is_socket() or not self.t.is_alive(), 600), "not listening"
        assert self.t.is_alive(), self.error

    def finish(self, timeout: float = 30) -> BaseException | None:
        self.stop.set()
        self.t.join(timeout)
        assert not self.t.is_alive()
        return self.error


def pings(s: socket.socket, seconds: float) -> int:
    end, n = time.monotonic() + seconds, 0
    while (left := end - time.monotonic()) > 0:
        s.settimeout(left)
        try:
            n += s.recv(4096) == b"WATCHDOG=1"
        except TimeoutError:
            break
    return n


def drain(s: socket.socket) -> None:
    s.setblocking(False)
    try:
        while True:
            s.recv(4096)
    except BlockingIOError:
        pass


@pytest.fixture()
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def test_watchdog_pings_only_while_inference_completes(seg, tmp_path, notify):
    gate = Gate(seg)
    run = Running(seg, tmp_path / "s.sock")
    notify.settimeout(30)
    assert notify.recv(4096).startswith(b"READY=1")
    assert pings(notify, 1.0) >= 2  # idle: heartbeat inferences keep it fresh
    assert gate.calls > 1  # the heartbeats ran through the session
    gate.open.clear()  # inference hangs from here on
    with pytest.raises(ServiceError):  # a client waiting on a hung service gets a typed error
        client.request(run.sock, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=0.5)
    time.sleep(0.5)
    drain(notify)
    assert pings(notify, 1.5) == 0  # longer than WatchdogSec without a ping: systemd restarts it
    gate.open.set()
    assert pings(notify, 2.0) >= 2  # resumes once inference completes again
    got = client.request(run.sock, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=10)
    assert np.array_equal(got["labels"], seg.segment(SCENE.rgb, SCENE.depth, SCENE.thermal).labels)
    assert run.finish() is None


def test_watchdog_window_option_and_busy_frames_keep_it_fresh(seg, tmp_path, notify):
    run = Running(seg, tmp_path / "s.sock", watchdog_window=0.3)
    notify.settimeout(30)
    assert notify.recv(4096).startswith(b"READY=1")
    for _ in range(20):  # frames count as completed inferences too
        client.request(run.sock, SCENE.rgb, SCENE.depth, SCENE.thermal)
    assert pings(notify, 0.6) >= 1
    assert run.finish() is None


def test_no_watchdog_for_another_pid(seg, tmp_path, notify, monkeypatch):
    monkeypatch.setenv("WATCHDOG_PID", "1")  # systemd watches some other process
    assert server.watchdog_seconds() is None
    run = Running(seg, tmp_path / "s.sock")
    notify.settimeout(30)
    assert notify.recv(4096).startswith(b"READY=1")
    assert pings(notify, 0.6) == 0
    assert run.finish() is None


def test_drain_timeout_with_a_hung_inference_raises_after_cleaning_up(seg, tmp_path):
    gate = Gate(seg)
    sock = tmp_path / "s.sock"
    run = Running(seg, sock, drain_timeout=0.5)
    run.wait_listening()
    gate.open.clear()
    c = connect(sock)
    c.sendall(frame(FRAME))
    time.sleep(0.2)
    t0 = time.monotonic()
    exc = run.finish()
    try:
        assert isinstance(exc, server.DrainTimeout) and "still inside the Segmenter" in str(exc)
        assert time.monotonic() - t0 < 5
        reply = protocol.recv_message(c, limit=1 << 31)
        assert meta(reply)["kind"] == "stopping"
        assert not sock.exists() and not sock.with_name("s.sock.lock").exists()
    finally:
        gate.open.set()


def test_unexpected_errors_are_answered_and_the_service_survives(seg, tmp_path, caplog):
    gate = Gate(seg)
    sock = tmp_path / "s.sock"
    run = Running(seg, sock)
    run.wait_listening()
    gate.fail = RuntimeError("the GPU fell off the bus")  # not an OmniUnetError
    reply = exchange(sock, frame(FRAME))
    assert meta(reply)["kind"] == "internal" and "RuntimeError" in error(reply)
    with pytest.raises(ServiceError, match="internal error"):
        client.request(sock, SCENE.rgb, SCENE.depth, SCENE.thermal)
    gate.fail = MemoryError()
    assert meta(exchange(sock, frame(FRAME)))["kind"] == "internal"
    gate.fail = None
    assert "labels" in exchange(sock, frame(FRAME))
    assert "unexpected error answering a request" in caplog.text
    assert run.finish() is None


def test_answer_never_raises():
    class Odd:  # not even a Segmenter: every call raises something else
        def segment(self, *a, **k):
            raise KeyError("boom")

        segment_registered = segment

    for req in ({}, {"rgb": np.zeros(3)}, {"rgb": np.zeros(3), "deadline_ms": np.zeros(4)},
                {"rgb": np.zeros(3), "registered": np.ones(5, bool)}):
        reply = server.answer(Odd(), req)
        assert set(reply) == {"meta"} and "error" in meta(reply)


def test_socket_claim_in_process(tmp_path):
    sock = tmp_path / "c.sock"
    with server.SocketClaim(sock) as claim:
        assert claim.lock_path.read_text().strip().isdigit()
        with pytest.raises(ServiceError, match="in use"):
            server.SocketClaim(sock)
        listener = claim.bind(8)
        with pytest.raises(ServiceError, match="in use"):
            server.SocketClaim(sock)
        listener.close()
    assert not sock.exists() and not claim.lock_path.exists()
    with pytest.raises(ServiceError, match="over the 107-byte limit"):
        server.SocketClaim(tmp_path / ("x" * 120))
    lock = tmp_path / "d.sock.lock"
    lock.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ServiceError, match="cannot open lock file"):
        server.SocketClaim(tmp_path / "d.sock")


def test_limits_are_checked():
    with pytest.raises(ValueError, match="budget"):
        server.Limits(budget=2**20)
    with pytest.raises(ValueError, match="workers"):
        server.Limits(workers=0)
    with pytest.raises(ValueError, match="read_timeout"):
        server.Limits(read_timeout=float("nan"))
