"""omniunet-serve: a real Unix socket, a real Segmenter, systemd notification."""

from __future__ import annotations

import io
import socket
import struct
import threading
import zipfile

import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.serve import client, protocol, server

from ..conftest import SMALL_CALIBRATION


@pytest.fixture()
def notify(tmp_path, monkeypatch):
    """A datagram socket standing in for systemd's $NOTIFY_SOCKET."""
    path = tmp_path / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(30)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    yield s
    s.close()


@pytest.fixture()
def running(small_onnx, tmp_path, notify):
    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    sock = tmp_path / "omniunet.sock"
    stop = threading.Event()
    t = threading.Thread(target=server.serve, args=(seg, sock, stop), daemon=True)
    t.start()
    assert notify.recv(4096).decode().startswith("READY=1")  # only once warm
    yield seg, sock, notify
    stop.set()
    t.join(timeout=30)
    assert not t.is_alive()


def test_serves_the_same_maps_as_the_segmenter(running):
    seg, sock, notify = running
    s = synthetic_scene(SMALL_CALIBRATION, seed=1)
    direct = seg.segment(s.rgb, s.depth, s.thermal)
    got = client.request(sock, s.rgb, s.depth, s.thermal)
    assert np.array_equal(got["labels"], direct.labels) and np.array_equal(got["confidence"], direct.confidence)
    assert got["modalities"] == ["rgb", "depth", "thermal"] and got["flags"] == {} and got["late"] is False
    no_thermal = client.request(sock, s.rgb, s.depth, deadline_ms=1e-3)
    assert no_thermal["flags"] == {"thermal_absent": 1, "late": 1} and no_thermal["late"] is True
    assert notify.recv(4096) == b"WATCHDOG=1"  # every WATCHDOG_USEC / 2


def test_bad_requests_get_reasons_and_the_service_survives(running):
    seg, sock, _ = running
    s = synthetic_scene(SMALL_CALIBRATION)
    with pytest.raises(InputError, match="RGB frame must be"):
        client.request(sock, s.rgb[1:], s.depth, s.thermal)

    def raw(payload: bytes) -> dict:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.settimeout(30)
            c.connect(str(sock))
            c.sendall(payload)
            return protocol.recv_message(c, limit=1 << 31)

    def error(reply):
        import json
        return json.loads(bytes(reply["meta"]).decode())["error"]

    assert "over the" in error(raw(struct.pack(">Q", 2**40)))  # refused unread
    assert "not an .npz" in error(raw(struct.pack(">Q", 5) + b"hello"))
    obj = io.BytesIO()
    np.savez(obj, rgb=np.array([object()], dtype=object))
    assert "not an .npz of plain arrays" in error(raw(struct.pack(">Q", len(obj.getvalue())) + obj.getvalue()))
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("rgb.npy", b"\0" * (300 * 2**20))
    assert "inflates to" in error(raw(struct.pack(">Q", len(bomb.getvalue())) + bomb.getvalue()))
    good = client.request(sock, s.rgb, s.depth, s.thermal)
    assert np.array_equal(good["labels"], seg.segment(s.rgb, s.depth, s.thermal).labels)


def test_registered_frames_and_prebuild(running, small_onnx, tmp_path, capsys):
    seg, sock, _ = running
    cal = tmp_path / "rig.json"
    SMALL_CALIBRATION.save(cal)
    s = synthetic_scene(SMALL_CALIBRATION)
    c0, c1 = SMALL_CALIBRATION.crop
    rgb = np.ascontiguousarray(s.rgb[:, c0:c1])
    got = client.request(sock, rgb, np.ascontiguousarray(s.depth[:, c0:c1]), None, registered=True)
    assert np.array_equal(got["labels"], seg.segment_registered(rgb, s.depth[:, c0:c1], None).labels)
    from omniunet_edge.cli import serve as serve_cli

    assert serve_cli.main(["--model", str(small_onnx), "--device", "cpu", "--calibration", str(cal), "--prebuild"]) == 0
    assert "ready on CPUExecutionProvider" in capsys.readouterr().out


def test_sd_notify_without_systemd(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert server.sd_notify("READY=1") is False


def test_sd_notify_to_a_missing_socket_does_not_raise(tmp_path, monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "gone"))
    assert server.sd_notify("WATCHDOG=1") is False


def test_serve_cli_refuses_an_unbindable_socket(small_onnx, tmp_path, capsys):
    from omniunet_edge.cli import serve as serve_cli

    cal = tmp_path / "rig.json"
    SMALL_CALIBRATION.save(cal)
    rc = serve_cli.main(["--model", str(small_onnx), "--device", "cpu", "--calibration", str(cal),
                         "--socket", str(tmp_path / "no" / "such" / "dir.sock")])
    assert rc == 1 and "omniunet-serve:" in capsys.readouterr().err
