"""omniunet-serve as a process: one owner per socket, clean stop under SIGTERM/SIGINT with
requests in flight, a bounded stop when inference hangs, the log lines operators read."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

from omniunet_edge.errors import OmniUnetError, ServiceError
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.serve import client, protocol

from ..conftest import SMALL_CALIBRATION
from .service import (
    GENEROUS_S,
    HANG_LAUNCHER,
    closed_by_peer,
    connect,
    error,
    exchange,
    frame,
    meta,
    wait_for,
)

SCENE = synthetic_scene(SMALL_CALIBRATION, seed=3)
FRAME = {"rgb": SCENE.rgb, "depth": SCENE.depth, "thermal": SCENE.thermal}


def good(sock) -> dict:
    return client.request(sock, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=30)


# -- one owner per socket ---------------------------------------------------------------


def test_second_instance_on_a_live_socket_is_refused(start):
    first = start()
    ino = os.stat(first.sock).st_ino
    assert f"INFO: listening on {first.sock} (CPUExecutionProvider)" in first.log()
    t0 = time.monotonic()
    second = start(ready=False)
    assert second.wait_exit() == 1
    assert time.monotonic() - t0 < 15  # refused before loading the model
    lines = second.log().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("omniunet-serve: ") and str(first.sock) in lines[0]
    assert f"pid {first.pid}" in lines[0] and "in use" in lines[0]
    assert os.stat(first.sock).st_ino == ino and first.proc.poll() is None
    assert np.array_equal(good(first.sock)["labels"], good(first.sock)["labels"])  # the first one still serves
    assert first.stop() == 0
    assert not first.sock.exists() and not first.lock.exists()


def test_a_live_socket_without_the_lock_is_not_taken_over(start, tmp_path):
    sock = tmp_path / "other.sock"
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # a server of some other program
    other.bind(str(sock))
    other.listen(1)
    try:
        svc = start(sock=sock, ready=False)
        assert svc.wait_exit() == 1
        line = svc.log().strip()
        assert "\n" not in line and "is live" in line and str(sock) in line
        assert sock.is_socket()
    finally:
        other.close()


def test_stale_socket_and_lock_are_replaced(start, tmp_path):
    sock = tmp_path / "s.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock))
    dead.close()  # the file stays, nobody listens: stale
    (tmp_path / "s.sock.lock").write_text("999999\n")  # left by a crashed run, not locked
    svc = start(sock=sock)
    assert "replacing the stale socket" in svc.log()
    good(sock)
    svc.kill()  # SIGKILL: socket and lock stay behind, stale
    assert sock.is_socket() and (tmp_path / "s.sock.lock").exists()
    again = start(sock=sock)
    good(sock)
    assert again.stop() == 0 and not sock.exists()


def test_socket_path_that_is_not_a_socket_is_left_alone(start, tmp_path):
    sock = tmp_path / "s.sock"
    sock.write_text("precious")
    svc = start(sock=sock, ready=False)
    assert svc.wait_exit() == 1
    assert "is not a socket" in svc.log() and sock.read_text() == "precious"


def test_missing_socket_directory_names_the_path(start, tmp_path):
    sock = tmp_path / "no" / "such" / "dir.sock"
    svc = start(sock=sock, ready=False)
    assert svc.wait_exit() == 1
    out = svc.log().strip()
    assert "\n" not in out and str(tmp_path / "no" / "such") in out and "does not exist" in out


def test_two_instances_racing_for_one_path(start, tmp_path):
    sock = tmp_path / "race.sock"
    a, b = start(sock=sock, ready=False), start(sock=sock, ready=False)
    assert wait_for(lambda: a.proc.poll() is not None or b.proc.poll() is not None, GENEROUS_S)
    loser, winner = (a, b) if a.proc.poll() is not None else (b, a)
    assert loser.wait_exit() == 1 and "in use" in loser.log()
    winner.wait_ready()
    good(sock)
    assert winner.stop() == 0


# -- stopping ---------------------------------------------------------------------------


def _sigterm_trial(start, sig=signal.SIGTERM) -> None:
    """SIGTERM with requests in flight: one still arriving, several queued, one inside the
    Segmenter; every one gets its map, the process exits 0 and removes socket and lock."""
    svc = start("--workers", "1")
    whole = frame(FRAME)
    queued = []
    for _ in range(4):  # whole requests, sent before the signal
        c = connect(svc.sock)
        c.sendall(whole)
        queued.append(c)
    partial = connect(svc.sock)
    partial.sendall(whole[: len(whole) // 3])  # mid-receive when the signal comes
    results: list = []

    def via_client():
        try:
            results.append(good(svc.sock))
        except OmniUnetError as exc:
            results.append(exc)

    threads = [threading.Thread(target=via_client) for _ in range(2)]
    for t in threads:
        t.start()
    time.sleep(0.02)
    svc.proc.send_signal(sig)
    time.sleep(0.05)
    partial.sendall(whole[len(whole) // 3:])
    for c in [*queued, partial]:
        with c:
            reply = protocol.recv_message(c, limit=1 << 31)
            assert "labels" in reply, meta(reply)
    for t in threads:
        t.join(30)
    for r in results:  # started around the signal: a map, or a clear refusal
        assert isinstance(r, (dict, ServiceError)), r
    rc = svc.wait_exit()
    log = svc.log()
    assert rc == 0, log
    assert "terminate called" not in log and "Traceback" not in log
    assert not svc.sock.exists() and not svc.lock.exists()


def test_sigterm_with_requests_in_flight_20_trials(start):
    for _ in range(20):
        _sigterm_trial(start)


def test_sigint_with_requests_in_flight(start):
    _sigterm_trial(start, signal.SIGINT)


def test_sigterm_with_idle_and_stalled_connections_stops_promptly(start):
    svc = start()  # default timeouts: read 10 s, drain 10 s
    idle = [connect(svc.sock) for _ in range(5)]
    stalled = connect(svc.sock)
    stalled.sendall(frame(FRAME)[:2000])  # a request that stops arriving
    time.sleep(0.2)
    t0 = time.monotonic()
    assert svc.stop() == 0 and time.monotonic() - t0 < 5  # neither holds the stop for 10 s
    for c in idle:
        with c:
            assert closed_by_peer(c, 5)
    with stalled:
        assert meta(protocol.recv_message(stalled, limit=1 << 31))["kind"] == "stopping"
    assert not svc.sock.exists() and not svc.lock.exists()
    with pytest.raises(ServiceError, match="no such socket"):
        good(svc.sock)


def test_sigterm_while_inference_hangs_stops_after_the_drain_timeout(start, tmp_path):
    gate = tmp_path / "hang"
    svc = start("--drain-timeout", "1", launcher=HANG_LAUNCHER, env={"OMNIUNET_TEST_HANG": str(gate)})
    try:
        gate.touch()
        c = connect(svc.sock)
        c.sendall(frame(FRAME))
        time.sleep(0.3)  # a worker is inside the (hung) session now
        t0 = time.monotonic()
        svc.proc.send_signal(signal.SIGTERM)
        reply = protocol.recv_message(c, limit=1 << 31)  # a clear error, not silence
        assert meta(reply)["kind"] == "stopping" and "drain timeout" in error(reply)
        rc = svc.wait_exit()
        took = time.monotonic() - t0
        log = svc.log()
        assert rc == 1 and took < 6, (rc, took, log)
        assert "still inside the Segmenter" in log and "terminate called" not in log
        assert not svc.sock.exists() and not svc.lock.exists()
    finally:
        gate.unlink(missing_ok=True)


def test_watchdog_of_a_process_stops_while_inference_hangs(start, tmp_path):
    gate = tmp_path / "hang"
    notify_path = tmp_path / "notify"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    env = {"OMNIUNET_TEST_HANG": str(gate), "NOTIFY_SOCKET": str(notify_path), "WATCHDOG_USEC": "1000000"}
    try:
        svc = start(launcher=HANG_LAUNCHER, env=env)
        notify.settimeout(5)
        assert notify.recv(4096).startswith(b"READY=1")
        assert notify.recv(4096) == b"WATCHDOG=1"
        gate.touch()
        time.sleep(1.0)  # past the 0.5 s window
        _drain(notify)
        assert _pings(notify, 1.5) == 0  # silent for longer than WatchdogSec: systemd restarts it
        assert "withholding WATCHDOG=1" in svc.log()
        gate.unlink()
        assert _pings(notify, 3) > 0
        assert svc.stop() == 0
    finally:
        gate.unlink(missing_ok=True)
        notify.close()


def _drain(s: socket.socket) -> None:
    s.setblocking(False)
    try:
        while True:
            s.recv(4096)
    except BlockingIOError:
        pass


def _pings(s: socket.socket, seconds: float) -> int:
    end, n = time.monotonic() + seconds, 0
    while (left := end - time.monotonic()) > 0:
        s.settimeout(left)
        try:
            n += s.recv(4096) == b"WATCHDOG=1"
        except TimeoutError:
            break
    return n


def test_read_timeout_answers_then_hangs_up_and_idle_connections_close(start):
    svc = start("--read-timeout", "0.5", "--idle-timeout", "0.8")
    stalled = connect(svc.sock)
    stalled.sendall(frame(FRAME)[:100])
    t0 = time.monotonic()
    reply = protocol.recv_message(stalled, limit=1 << 31)
    assert meta(reply)["kind"] == "timeout" and 0.4 < time.monotonic() - t0 < 5
    assert closed_by_peer(stalled, 5)
    idle = connect(svc.sock)
    assert closed_by_peer(idle, 5)  # closed silently after the idle timeout
    keep = connect(svc.sock)  # keep-alive: two requests on one connection, back to back
    keep.sendall(frame(FRAME) + frame(FRAME))
    assert "labels" in protocol.recv_message(keep, limit=1 << 31)
    assert "labels" in protocol.recv_message(keep, limit=1 << 31)
    keep.close()
    assert exchange(svc.sock, frame(FRAME))["labels"].shape == tuple(SMALL_CALIBRATION.output_size)
    assert svc.stop() == 0
