"""Shared fixtures. Exports are slow (tens of seconds for the published architecture), so
each model is exported once per test run. They need the export extra (torch); without it
the tests that use them skip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from omniunet_edge.sample import SMALL_ARCHITECTURE, SMALL_RIG

DATA = Path(__file__).parent / "data"
REFERENCE = DATA / "reference"
FIXTURE_SIZES = ((128, 160), (360, 450))
#: A reduced architecture for fast tests: same structure, five stages, narrow and shallow.
SMALL = SMALL_ARCHITECTURE
SMALL_SIZE = SMALL_RIG.output_size  # (72, 104)
#: The MaRTA rig scaled down 8x, cropped to SMALL_SIZE.
SMALL_CALIBRATION = SMALL_RIG


def reference_logits(h: int, w: int) -> np.ndarray:
    return np.load(REFERENCE / f"logits_{h}x{w}.npy")


def reference_labels(h: int, w: int) -> np.ndarray:
    return np.load(REFERENCE / f"labels_{h}x{w}.npy")


def manifest() -> dict:
    return json.loads((REFERENCE / "state_dict_manifest.json").read_text())


@pytest.fixture(scope="session", autouse=True)
def _session_cache(tmp_path_factory):
    """No test writes the user's cache: compiled OpenVINO models, ``device="auto"``'s choice
    records and default models go to a folder of this run (``OMNIUNET_CACHE``); a test that
    needs its own sets its own."""
    mp = pytest.MonkeyPatch()
    mp.setenv("OMNIUNET_CACHE", str(tmp_path_factory.mktemp("omniunet-cache")))
    yield
    mp.undo()


@pytest.fixture(scope="session")
def torch():
    torch = pytest.importorskip("torch")
    torch.set_grad_enabled(False)
    return torch


@pytest.fixture(scope="session")
def reference_state_dict(torch) -> dict:
    """The published architecture's state_dict with the fixture's rule weights."""
    from omniunet_export.model import OmniUnet
    from omniunet_export.reference import rule_state_dict

    return rule_state_dict(OmniUnet().state_dict())


@pytest.fixture(scope="session")
def reference_model(reference_state_dict):
    from omniunet_export.model import OmniUnet

    m = OmniUnet().eval()
    m.load_state_dict(reference_state_dict, strict=True)
    return m


@pytest.fixture(scope="session")
def reference_onnx(tmp_path_factory, reference_state_dict) -> dict[tuple[int, int], Path]:
    """The rule-weight checkpoint exported (and verified) at both fixture sizes."""
    from omniunet_export.exporter import export_onnx

    out = tmp_path_factory.mktemp("reference_onnx")
    return {
        (h, w): export_onnx(reference_state_dict, out / f"ref_{h}x{w}.onnx", height=h, width=w)
        for h, w in FIXTURE_SIZES
    }


@pytest.fixture(scope="session")
def small_config(torch):
    from omniunet_export.model import OmniUnetConfig

    return OmniUnetConfig(**SMALL)


@pytest.fixture(scope="session")
def small_state_dict(small_config) -> dict:
    from omniunet_export.model import OmniUnet
    from omniunet_export.reference import rule_state_dict

    return rule_state_dict(OmniUnet(small_config).state_dict())


@pytest.fixture(scope="session")
def small_model(small_config, small_state_dict):
    from omniunet_export.model import OmniUnet

    m = OmniUnet(small_config).eval()
    m.load_state_dict(small_state_dict, strict=True)
    return m


@pytest.fixture(scope="session")
def small_onnx(tmp_path_factory, small_state_dict) -> Path:
    """The reduced architecture with rule weights, exported at SMALL_SIZE."""
    from omniunet_export.exporter import export_onnx

    h, w = SMALL_SIZE
    return export_onnx(small_state_dict, tmp_path_factory.mktemp("small") / "small.onnx", height=h, width=w)


@pytest.fixture(scope="session")
def tiny_720_onnx(tmp_path_factory, small_config) -> Path:
    """The reduced architecture, untrained, at the MaRTA size 720x900 (for the harness)."""
    from omniunet_export.exporter import export_onnx

    out = tmp_path_factory.mktemp("tiny720") / "tiny720.onnx"
    return export_onnx(None, out, untrained=True, untrained_config=small_config, verify=False)
