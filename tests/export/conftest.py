from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from omniunet_export.exporter import export_onnx  # noqa: E402
from omniunet_export.model import OmniUnet, OmniUnetConfig  # noqa: E402
from omniunet_export.reference import rule_state_dict  # noqa: E402

from ..conftest import FIXTURE_SIZES, SMALL, SMALL_SIZE  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _no_grad():
    torch.set_grad_enabled(False)
    yield


@pytest.fixture(scope="session")
def reference_state_dict() -> dict:
    """The published architecture's state_dict with the fixture's rule weights."""
    return rule_state_dict(OmniUnet().state_dict())


@pytest.fixture(scope="session")
def reference_model(reference_state_dict) -> OmniUnet:
    m = OmniUnet().eval()
    m.load_state_dict(reference_state_dict, strict=True)
    return m


@pytest.fixture(scope="session")
def reference_onnx(tmp_path_factory, reference_state_dict) -> dict[tuple[int, int], Path]:
    """The rule-weight checkpoint exported (and verified) at both fixture sizes."""
    out = tmp_path_factory.mktemp("reference_onnx")
    return {
        (h, w): export_onnx(reference_state_dict, out / f"ref_{h}x{w}.onnx", height=h, width=w)
        for h, w in FIXTURE_SIZES
    }


@pytest.fixture(scope="session")
def small_config() -> OmniUnetConfig:
    return OmniUnetConfig(**SMALL)


@pytest.fixture(scope="session")
def small_state_dict(small_config) -> dict:
    return rule_state_dict(OmniUnet(small_config).state_dict())


@pytest.fixture(scope="session")
def small_model(small_config, small_state_dict) -> OmniUnet:
    m = OmniUnet(small_config).eval()
    m.load_state_dict(small_state_dict, strict=True)
    return m


@pytest.fixture(scope="session")
def small_onnx(tmp_path_factory, small_state_dict) -> Path:
    h, w = SMALL_SIZE
    return export_onnx(small_state_dict, tmp_path_factory.mktemp("small") / "small.onnx", height=h, width=w)
