"""The untrained default model of the CLIs (``cli.common.default_model``): found in the
cache, else made by the ``omniunet-export --untrained`` command in a child process (the
runtime imports nothing of the exporter), with one-line refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from omniunet_edge import cache
from omniunet_edge.cli import common
from omniunet_edge.contract import ModelInfo
from omniunet_edge.engines import read_metadata
from omniunet_edge.errors import ModelError


@pytest.fixture
def exporter():
    """The real ``omniunet-export`` child needs the export extra."""
    pytest.importorskip("torch", reason="the untrained export needs torch (the export extra)")


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_a_cached_model_is_used_as_it_is(cache_dir, monkeypatch):
    path = cache.untrained_model_path(72, 104)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not read here")

    def no_child(*args, **kwargs):
        raise AssertionError("no export when the model is cached")

    monkeypatch.setattr(subprocess, "Popen", no_child)
    assert common.default_model(72, 104) == path


def test_without_torch_it_says_what_to_install(cache_dir, monkeypatch):
    monkeypatch.setattr(common.importlib.util, "find_spec", lambda name: None if name == "torch" else object())
    with pytest.raises(ModelError, match=r"no cached untrained model at .*omniunet_untrained_720x900\.onnx; making one"
                                         r" needs the export extra: pip install '\.\[export\]'"):
        common.default_model()


def test_a_failed_export_is_one_line_naming_the_command(exporter, cache_dir, capfd):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a PID that no longer runs
    stale = cache.untrained_model_path(0, 9).with_name(f".omniunet_untrained_0x9.onnx.{dead.pid}.partial")
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"left by a killed export")
    running = stale.with_name(f".omniunet_untrained_0x9.onnx.{os.getpid()}.partial")
    running.write_bytes(b"another export, still running")
    with pytest.raises(ModelError, match=r"omniunet-export --untrained exited 1; its line above says why") as err:
        common.default_model(0, 9)  # the exporter refuses the size
    assert "\n" not in str(err.value)
    assert "omniunet-export: input size must be positive, got 0x9" in capfd.readouterr().err
    assert not cache.untrained_model_path(0, 9).exists() and not stale.exists()
    assert running.read_bytes() == b"another export, still running"  # its process still runs


def test_an_interrupted_export_leaves_no_partial_file(exporter, cache_dir):
    """Ctrl-C while the child exports: the child is stopped with SIGTERM and removes its
    .partial file (hundreds of MB in the cache otherwise); the interruption goes on up.

    No clock decides: the signal goes as soon as the child's .partial file is seen. Should a
    loaded machine finish the export between two looks (no .partial ever seen), the model is
    removed and the export tried again, up to three times."""
    path = cache.untrained_model_path(64, 96)
    for _attempt in range(3):
        finished, sent = threading.Event(), threading.Event()

        def interrupt_once_writing() -> None:
            while not finished.is_set():
                if list(path.parent.glob(".*.partial")):
                    os.kill(os.getpid(), signal.SIGINT)
                    sent.set()
                    return
                time.sleep(0.005)

        t = threading.Thread(target=interrupt_once_writing, daemon=True)
        t.start()
        try:
            common.default_model(64, 96)
            finished.set()
            t.join()
            if sent.is_set():  # the signal came as the export ended: it is delivered here
                for _ in range(6000):
                    time.sleep(0.1)
        except KeyboardInterrupt:
            t.join()
            assert sent.is_set()
            if not path.exists():  # interrupted while writing: nothing left behind
                assert list(path.parent.iterdir()) == []
                return
        path.unlink()  # the export ended before the signal: again
    pytest.fail("three exports ended before their .partial file was seen")


def test_the_export_command_makes_the_cached_model(exporter, cache_dir):
    """The real child: the published architecture, untrained, at a small size (~400 MB of
    weights, about half a minute)."""
    path = common.default_model(64, 96)
    try:
        assert path == cache.untrained_model_path(64, 96) and path.is_file()
        info = ModelInfo.from_metadata(read_metadata(path))
        assert (info.height, info.width, info.untrained) == (64, 96, True)
        assert common.default_model(64, 96) == path  # cached now
    finally:
        path.unlink(missing_ok=True)
