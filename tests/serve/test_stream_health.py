"""The service's replies carry the stream rules' flags (omniunet_edge.health): a real socket,
a real Segmenter served in this process, a stuck thermal camera sent frame after frame."""

from __future__ import annotations

import socket
import threading

import pytest

from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.serve import client, server

from ..conftest import SMALL_CALIBRATION


@pytest.fixture()
def served(small_onnx, tmp_path, monkeypatch):
    """A Segmenter served on a socket in this process; yields the socket once READY=1."""
    notify_path = tmp_path / "notify"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.settimeout(60)  # a bound on a hang only: READY comes after one warm-up frame
    monkeypatch.setenv("NOTIFY_SOCKET", str(notify_path))
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    sock = tmp_path / "omniunet.sock"
    stop = threading.Event()
    t = threading.Thread(target=server.serve, args=(seg, sock, stop), daemon=True)
    t.start()
    assert notify.recv(4096).decode().startswith("READY=1")
    yield sock
    stop.set()
    t.join(timeout=60)
    assert not t.is_alive()
    notify.close()


def test_a_stuck_thermal_camera_is_flagged_in_the_reply(served):
    """Six frames of a still rover whose thermal frame never changes: replies 1-4 carry no
    flag, reply 5 ``thermal_stuck: 5`` and reply 6 ``thermal_stuck: 6``; the map is served
    all the same."""
    stuck = synthetic_scene(SMALL_CALIBRATION, seed=0).thermal
    replies = [client.request(served, s.rgb, s.depth, stuck, timeout=120)
               for s in (synthetic_scene(SMALL_CALIBRATION, seed=k) for k in range(6))]
    assert [r["flags"] for r in replies] == [{}] * 4 + [{"thermal_stuck": 5}, {"thermal_stuck": 6}]
    assert all(r["modalities"] == ["rgb", "depth", "thermal"] and r["labels"].shape == SMALL_CALIBRATION.output_size
               for r in replies)
