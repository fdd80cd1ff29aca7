"""Shared fixtures. Exports are slow (tens of seconds for the published architecture), so
each model is exported once per test run. They need the export extra (torch); without it
the tests that use them skip."""

from __future__ import annotations

import json
import os
import shutil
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


#: Exports made elsewhere, for the torch-free jobs (Python 3.10, JetPack's; scripts/test-py310):
#: with $OMNIUNET_TEST_MODELS naming a folder that :func:`write_prebuilt` filled (on the x86
#: Python 3.11 venv, which has torch), ``small_onnx`` and ``tiny_720_onnx`` are copies of its
#: files and no test exports; the tests that need torch itself skip as they do without it.
PREBUILT = os.environ.get("OMNIUNET_TEST_MODELS")
PREBUILT_FILES = {"small_onnx": "small.onnx", "tiny_720_onnx": "tiny720.onnx"}


def write_frames(folder: str | Path, seeds, calibration=SMALL_CALIBRATION) -> Path:
    """Registered frames of the varied synthetic scenes of ``seeds`` in the labelled BASEPROD
    layout (``imgs/``, ``depths/``, ``thermals/``): what ``--int8-frames`` and
    ``--evidence-frames`` read."""
    import cv2

    from omniunet_edge.registration import Registrar
    from omniunet_edge.sample import synthetic_scene

    folder = Path(folder)
    reg = Registrar(calibration)
    for d in ("imgs", "depths", "thermals"):
        (folder / d).mkdir(parents=True, exist_ok=True)
    for k, seed in enumerate(seeds):
        s = synthetic_scene(calibration, seed=seed, vary=True)
        depth = s.depth.astype(np.float64)
        cv2.imwrite(str(folder / "imgs" / f"{k}.png"), np.ascontiguousarray(reg.crop(s.rgb))[..., ::-1])
        np.savetxt(folder / "depths" / f"{k}d.csv", reg.crop(depth), delimiter=",", fmt="%.2f")
        np.savetxt(folder / "thermals" / f"{k}t.csv", reg.register(s.thermal, depth), delimiter=",", fmt="%.2f")
    return folder


def _export_small(state_dict, out: Path) -> Path:
    from omniunet_export.exporter import export_onnx

    h, w = SMALL_SIZE
    return export_onnx(state_dict, out, height=h, width=w)


def _export_tiny_720(config, out: Path) -> Path:
    from omniunet_export.exporter import export_onnx

    return export_onnx(None, out, untrained=True, untrained_config=config, verify=False)


def write_prebuilt(folder: str | Path) -> None:
    """Export the models of :data:`PREBUILT_FILES` into ``folder`` (needs torch)."""
    import torch

    from omniunet_export.model import OmniUnet, OmniUnetConfig
    from omniunet_export.reference import rule_state_dict

    torch.set_grad_enabled(False)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    config = OmniUnetConfig(**SMALL)
    _export_small(rule_state_dict(OmniUnet(config).state_dict()), folder / PREBUILT_FILES["small_onnx"])
    _export_tiny_720(config, folder / PREBUILT_FILES["tiny_720_onnx"])


def _prebuilt(fixture: str, tmp_path_factory) -> Path:
    src = Path(PREBUILT) / PREBUILT_FILES[fixture]
    if not src.is_file():
        pytest.fail(f"$OMNIUNET_TEST_MODELS has no {src.name}: fill it with tests.conftest.write_prebuilt")
    return Path(shutil.copy(src, tmp_path_factory.mktemp(fixture) / src.name))


@pytest.fixture(scope="session")
def small_onnx(request, tmp_path_factory) -> Path:
    """The reduced architecture with rule weights, exported at SMALL_SIZE."""
    if PREBUILT:
        return _prebuilt("small_onnx", tmp_path_factory)
    return _export_small(request.getfixturevalue("small_state_dict"), tmp_path_factory.mktemp("small") / "small.onnx")


@pytest.fixture(scope="session")
def tiny_720_onnx(request, tmp_path_factory) -> Path:
    """The reduced architecture, untrained, at the MaRTA size 720x900 (for the harness)."""
    if PREBUILT:
        return _prebuilt("tiny_720_onnx", tmp_path_factory)
    return _export_tiny_720(request.getfixturevalue("small_config"), tmp_path_factory.mktemp("tiny720") / "tiny720.onnx")
