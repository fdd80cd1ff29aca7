"""Fixtures of the service tests: the reduced model's rig on disk, real ``omniunet-serve``
processes (killed at teardown if a test left one running)."""

from __future__ import annotations

import pytest

from ..conftest import SMALL_CALIBRATION
from .service import Service


@pytest.fixture(scope="session")
def rig(tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "rig.json"
    SMALL_CALIBRATION.save(path)
    return path


@pytest.fixture()
def start(small_onnx, rig, tmp_path):
    """``start(*args, sock=..., env=..., launcher=...)``: a Service on the reduced model."""
    started: list[Service] = []

    def _start(*extra: str, ready: bool = True, **kw) -> Service:
        svc = Service(tmp_path, small_onnx, rig, *extra, **kw)
        started.append(svc)
        return svc.wait_ready() if ready else svc

    yield _start
    for svc in started:
        svc.kill()
