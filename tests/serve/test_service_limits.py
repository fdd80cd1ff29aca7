"""omniunet-serve's bounds, measured on the real process: threads under 200 stalled
connections, RSS under 8 stalled 64 MB requests, hostile .npz members answered before any
allocation, concurrent clients, and a client that raises only OmniUnetError."""

from __future__ import annotations

import io
import socket
import struct
import threading
import time
import zipfile
from collections import Counter

import numpy as np
import pytest

from omniunet_edge.errors import InputError, OmniUnetError, ServiceError
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.serve import client, protocol

from ..conftest import SMALL_CALIBRATION
from .service import (
    closed_by_peer,
    connect,
    error,
    exchange,
    frame,
    meta,
    npy_header,
    npz,
    open_fds,
    prefixed,
    proc_status,
    wait_for,
    zip_bomb,
    zipped,
)

SCENE = synthetic_scene(SMALL_CALIBRATION, seed=4)
FRAME = {"rgb": SCENE.rgb, "depth": SCENE.depth, "thermal": SCENE.thermal}
MiB = 2**20
#: Threads the service may add to what numpy, OpenCV and ONNX Runtime start: the I/O thread
#: and the workers (2 by default).
OWN_THREADS = 1 + 2


def npz_compressed(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def good(sock, timeout: float = 30) -> dict:
    return client.request(sock, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=timeout)


class Peak:
    """The highest VmRSS (kB) of a process, sampled every 10 ms while in the block."""

    def __init__(self, pid: int) -> None:
        self.pid, self.kb, self._stop = pid, 0, threading.Event()

    def __enter__(self):
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            try:
                self.kb = max(self.kb, proc_status(self.pid, "VmRSS"))
            except (FileNotFoundError, ProcessLookupError):
                return

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()


# -- threads ----------------------------------------------------------------------------


def test_200_stalled_connections_keep_threads_bounded_and_are_closed(start):
    svc = start("--read-timeout", "1", "--idle-timeout", "1.5")
    _concurrent(svc.sock, 4)  # every worker has run once
    base = svc.status("Threads")
    stalled = []
    for i in range(200):
        try:
            c = connect(svc.sock, timeout=10)
        except (BlockingIOError, ConnectionRefusedError):  # a full backlog answers EAGAIN
            continue
        try:
            if i % 3 == 1:
                c.send(b"\0\0\0")  # part of a length prefix
            elif i % 3 == 2:
                c.send(frame(FRAME)[:5000])  # part of a request
        except (BrokenPipeError, ConnectionResetError):
            pass  # past max_connections: answered busy and closed already
        stalled.append(c)
    time.sleep(0.3)
    during = svc.status("Threads")
    assert during == base, (base, during)  # no thread per connection
    assert during <= base <= 16  # numpy/OpenCV/ORT threads + OWN_THREADS on this machine
    assert open_fds(svc.pid) < 64 + 40  # max_connections + the process's own files
    got = good(svc.sock)  # a real client still gets its map (an idle stalled one makes room)
    assert got["labels"].shape == tuple(SMALL_CALIBRATION.output_size)
    t0 = time.monotonic()
    assert all(closed_by_peer(c, 10) for c in stalled)  # every one is hung up on, none kept
    assert time.monotonic() - t0 < 8
    for c in stalled:
        c.close()
    assert svc.status("Threads") == base
    assert wait_for(lambda: open_fds(svc.pid) < 40, 60)
    assert svc.stop() == 0


# -- memory -----------------------------------------------------------------------------


def test_8_stalled_64mb_requests_keep_rss_within_the_budget(start):
    svc = start("--read-timeout", "3", "--busy-wait", "1")  # default budget: 256 MiB
    good(svc.sock)
    base = svc.status("VmRSS")
    body = b"\0" * (60 * MiB)
    replies: list = []

    def stall():
        c = connect(svc.sock)
        try:
            c.sendall(struct.pack(">Q", 64 * MiB))
            try:
                c.sendall(body)  # 60 of the 64 announced MB, then nothing
            except (BrokenPipeError, ConnectionResetError):
                pass  # refused busy mid-send: the reply is waiting
            replies.append(meta(protocol.recv_message(c, limit=1 << 31)))
        except Exception as exc:  # noqa: BLE001 - recorded, asserted below
            replies.append(exc)
        finally:
            c.close()

    with Peak(svc.pid) as peak:
        threads = [threading.Thread(target=stall) for _ in range(8)]
        for t in threads:
            t.start()
        small = good(svc.sock, timeout=30)  # waits for room (busy retries), then is served
        for t in threads:
            t.join(30)
    grew_mb = (peak.kb - base) / 1024
    assert grew_mb < 256 + 16, grew_mb  # within the 256 MiB budget (4 x 60 MB admitted)
    kinds = Counter(r["kind"] if isinstance(r, dict) else repr(r) for r in replies)
    assert kinds == {"busy": 4, "timeout": 4}, kinds
    assert small["labels"].shape == tuple(SMALL_CALIBRATION.output_size)
    assert wait_for(lambda: svc.status("VmRSS") < base + 32 * 1024, 60)  # given back
    assert svc.stop() == 0


def _hostile_cases() -> list[tuple[str, bytes, str]]:
    """(name, whole message on the wire, what the error reply must say)."""
    s = SCENE
    cases = [
        ("length 2^40", struct.pack(">Q", 2**40), "over the"),
        ("length 2^64-1", struct.pack(">Q", 2**64 - 1), "over the"),
        ("empty message", struct.pack(">Q", 0), "empty message"),
        ("not a zip", prefixed(b"hello"), "not an .npz"),
        ("object dtype", prefixed(npz(rgb=np.array([object()], dtype=object))), "not an .npz of plain arrays"),
        ("structured dtype", prefixed(npz(rgb=np.zeros(3, dtype=[("a", "<f4")]))), "dtype"),
        ("string dtype", prefixed(npz(rgb=np.array(["x"]))), "dtype"),
        ("complex dtype", prefixed(npz(rgb=np.zeros(3, complex))), "dtype"),
        ("datetime dtype", prefixed(npz(rgb=np.zeros(3, "datetime64[s]"))), "dtype"),
        ("zip bomb, raw member", prefixed(zip_bomb(300 * MiB, header=False)), "inflates to"),
        ("zip bomb, npy member", prefixed(zip_bomb(250 * MiB)), "inflates to"),
        ("2^45-byte header v1.0", prefixed(zipped([("rgb.npy", npy_header((2**15, 2**27)))])), "declares"),
        ("2^45-byte header v2.0", prefixed(zipped([("rgb.npy", npy_header((2**42,), version=(2, 0)))])), "declares"),
        ("2^80 elements", prefixed(zipped([("rgb.npy", npy_header((2**40, 2**40), "|u1"))])), "declares"),
        ("members declaring too much together",
         prefixed(zipped([("rgb.npy", npy_header((40 * MiB,), "|u1")), ("depth.npy", npy_header((40 * MiB,), "|u1"))])),
         "request declares"),
        ("20000 members", prefixed(zipped([(f"m{i}.npy", b"") for i in range(20000)])), "members"),
        ("lzma member", prefixed(zipped([("rgb.npy", npy_header((3,), "|u1") + b"abc")], zipfile.ZIP_LZMA)),
         "compression method"),
        ("bzip2 member", prefixed(zipped([("rgb.npy", npy_header((3,), "|u1") + b"abc")], zipfile.ZIP_BZIP2)),
         "compression method"),
        ("npy format 3.0", prefixed(zipped([("rgb.npy", npy_header((3,), "|u1", (3, 0)) + b"abc")])), "3.0"),
        ("npy garbage header", prefixed(zipped([("rgb.npy", b"\x93NUMPY\x01\x00\x10\x00{'descr': x}    \n")])),
         "no valid .npy header"),
        ("not npy at all", prefixed(zipped([("rgb.npy", b"just some bytes")])), "no valid .npy header"),
        ("data shorter than its header says", prefixed(zipped([("rgb.npy", npy_header((50 * MiB,), "|u1") + b"ab")])),
         "EOF"),
        ("20 dimensions", prefixed(zipped([("rgb.npy", npy_header((1,) * 20, "|u1") + b"a")])), "dimensions"),
        ("duplicate member", prefixed(zipped([("rgb.npy", npy_header((1,), "|u1") + b"a")] * 2)), "twice"),
        ("truncated zip", prefixed(npz(rgb=s.rgb)[:-40]), "not an .npz"),
        ("no rgb", frame({"depth": s.depth}), "no 'rgb'"),
        ("rgb of the wrong shape", frame({"rgb": s.rgb[1:], "depth": s.depth}), "RGB frame must be"),
        ("rgb as float", frame({"rgb": s.rgb.astype(np.float64)}), ""),
        ("rgb 0-d", frame({"rgb": np.uint8(3)}), ""),
        ("deadline_ms an array", frame({**FRAME, "deadline_ms": np.zeros(10)}), "malformed request"),
        ("registered an array", frame({**FRAME, "registered": np.ones(10, bool)}), "malformed request"),
        ("deadline_ms NaN", frame({**FRAME, "deadline_ms": np.float64("nan")}), ""),
        ("registered, wrong size", frame({**FRAME, "registered": np.bool_(True)}), ""),
    ]
    return cases


def test_hostile_messages_get_error_replies_and_the_service_keeps_serving(start):
    svc = start()
    reference = good(svc.sock)["labels"]
    base_threads = svc.status("Threads")
    with Peak(svc.pid) as peak:
        base = svc.status("VmRSS")
        for name, data, says in _hostile_cases():
            reply = exchange(svc.sock, data)
            m = meta(reply)
            assert "error" in m and m["kind"] == "input" and says in m["error"], (name, m)
            assert "\n" not in m["error"]
        bombs: list = []  # six concurrent zip bombs: refused from their zip directories
        bomb = prefixed(zip_bomb(250 * MiB))
        threads = [threading.Thread(target=lambda: bombs.append(error(exchange(svc.sock, bomb)))) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert len(bombs) == 6 and all("inflates to" in e for e in bombs)
    assert (peak.kb - base) / 1024 < 64, (peak.kb - base) / 1024  # no member was ever inflated
    compressed = prefixed(npz_compressed(**FRAME))  # np.savez_compressed: deflated members are served
    assert np.array_equal(exchange(svc.sock, compressed)["labels"], reference)
    half = connect(svc.sock)  # a client that hangs up mid-request
    half.sendall(frame(FRAME)[:3000])
    half.close()
    assert np.array_equal(good(svc.sock)["labels"], reference)
    assert svc.status("Threads") == base_threads and svc.proc.poll() is None
    assert "Traceback" not in svc.log()
    assert svc.stop() == 0


def test_budget_parks_then_answers_busy(start):
    svc = start("--budget-mb", "128", "--busy-wait", "0.5", "--read-timeout", "4")
    holders = []
    for _ in range(2):  # 2 x 64 MB announced: the whole 128 MiB budget
        c = connect(svc.sock)
        c.sendall(struct.pack(">Q", 64 * MiB) + b"\0" * 1000)
        holders.append(c)
    time.sleep(0.2)
    t0 = time.monotonic()
    reply = exchange(svc.sock, frame(FRAME))  # a raw client: one try, no retry
    assert meta(reply)["kind"] == "busy" and meta(reply)["busy"] is True
    assert 0.4 < time.monotonic() - t0 < 3
    with pytest.raises(ServiceError, match="busy"):
        good(svc.sock, timeout=1.0)  # the client retries within its timeout, then says busy
    got = client.request(svc.sock, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=None)  # room after 4 s
    assert got["labels"].shape == tuple(SMALL_CALIBRATION.output_size)
    for c in holders:
        c.close()
    assert svc.stop() == 0


# -- clients ----------------------------------------------------------------------------


def _concurrent(sock, n: int) -> Counter:
    results: list = []

    def one():
        try:
            got = good(sock, timeout=60)
            results.append("ok" if got["labels"].shape == tuple(SMALL_CALIBRATION.output_size) else "bad map")
        except OmniUnetError as exc:
            results.append(type(exc).__name__)
        except BaseException as exc:  # noqa: BLE001 - the failure this test looks for
            results.append(f"untyped {exc!r}")

    threads = [threading.Thread(target=one) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(90)
    return Counter(results)


def test_concurrent_clients_all_get_maps(start):
    svc = start()
    _concurrent(svc.sock, 4)  # every worker has run once
    base = svc.status("Threads")
    for n in (32, 64):
        assert _concurrent(svc.sock, n) == {"ok": n}
    assert svc.status("Threads") == base
    assert svc.stop() == 0


def test_more_clients_than_connections_queue_or_get_typed_errors(start):
    """96 clients against 8 connections and a backlog of 4. The contract, whatever the
    machine's load: every client gets a map or a typed ServiceError (busy, or no answer
    within its 60 s), never anything else; the 12 the service can hold at once are answered;
    and the service still answers afterwards. How many of the rest win their retries within
    the timeout depends on the machine (all 96 on a quiet 2-core one, 95 under load)."""
    svc = start("--max-connections", "8", "--backlog", "4")
    got = _concurrent(svc.sock, 96)
    assert sum(got.values()) == 96 and set(got) <= {"ok", "ServiceError"}, got
    assert got["ok"] >= 8 + 4, got
    assert good(svc.sock, timeout=60)["labels"].shape == tuple(SMALL_CALIBRATION.output_size)
    assert svc.stop() == 0


def test_client_failures_are_typed(start, tmp_path):
    with pytest.raises(ServiceError, match="no such socket"):
        client.request(tmp_path / "absent.sock", SCENE.rgb, timeout=2)
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(stale))
    s.close()
    with pytest.raises(ServiceError, match="refused"):
        client.request(stale, SCENE.rgb, timeout=2)
    with pytest.raises(InputError, match="dtype object"):
        client.request(stale, np.array([object()]), timeout=2)
    with pytest.raises(InputError, match="over the 1000-byte limit"):  # checked here, nothing sent
        client.request(stale, SCENE.rgb, SCENE.depth, max_request=1000, timeout=2)
    with pytest.raises(InputError, match="timeout must be"):
        client.request(stale, SCENE.rgb, timeout=-1)
    for behaviour, says in (("silent", "waiting for the reply of .* timed out after 1 s"), ("half", "closed the connection"),
                            ("garbage", "malformed reply"), ("close", "closed the connection"),
                            ("huge", "malformed reply"), ("declares", "malformed reply"),
                            ("bad meta", "malformed reply"), ("no labels", "malformed reply")):
        path = tmp_path / f"{behaviour}.sock"
        fake = _FakeService(path, behaviour)
        try:
            t0 = time.monotonic()
            with pytest.raises(ServiceError, match=says):
                client.request(path, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=1.0)
            assert time.monotonic() - t0 < 5
        finally:
            fake.close()
    svc = start("--max-request-mb", "0.05", "--max-decoded-mb", "1")  # the frame is ~100 kB
    with pytest.raises(InputError, match="over the 52428-byte limit"):  # the service's reason, not BrokenPipe
        client.request(svc.sock, SCENE.rgb, SCENE.depth, SCENE.thermal, timeout=10)
    with pytest.raises(InputError, match="RGB frame must be"):
        client.request(svc.sock, SCENE.rgb[1:, :, :1].copy(), timeout=10)
    assert svc.stop() == 0
    with pytest.raises(ServiceError):  # stopped: socket gone
        client.request(svc.sock, SCENE.rgb, timeout=2)


class _FakeService:
    """A Unix socket server that misbehaves in one way, in a thread."""

    def __init__(self, path, behaviour: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(8)
        self.behaviour = behaviour
        self.conns: list[socket.socket] = []
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        try:
            c, _ = self.sock.accept()
        except OSError:
            return
        self.conns.append(c)
        c.settimeout(5)
        try:
            (n,) = struct.unpack(">Q", c.recv(8, socket.MSG_WAITALL))
            c.recv(n, socket.MSG_WAITALL)
            if self.behaviour == "half":
                reply = frame({"meta": protocol.encode_meta({"error": "x"})})
                c.sendall(reply[: len(reply) // 2])
                c.close()
            elif self.behaviour == "garbage":
                c.sendall(prefixed(b"not an npz at all"))
            elif self.behaviour == "close":
                c.close()
            elif self.behaviour == "huge":  # a reply that would take 1 TB
                c.sendall(struct.pack(">Q", 2**40))
            elif self.behaviour == "declares":  # a reply whose array header declares 2^45 bytes
                c.sendall(prefixed(zipped([("labels.npy", npy_header((2**42,)))])))
            elif self.behaviour == "bad meta":
                c.sendall(frame({"meta": np.frombuffer(b"\xff{not json", np.uint8)}))
            elif self.behaviour == "no labels":
                c.sendall(frame({"meta": protocol.encode_meta({"late": False})}))
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()
        for c in self.conns:
            c.close()
