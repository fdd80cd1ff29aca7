"""The torch-free side of the contract."""

from __future__ import annotations

import subprocess
import sys

import pytest

from omniunet_edge import contract
from omniunet_edge.contract import ModelInfo, parse_class_file
from omniunet_edge.errors import ModelError


def _info(**kw) -> ModelInfo:
    base = dict(contract_version=contract.CONTRACT_VERSION, height=720, width=900,
                classes=contract.BASEPROD_CLASSES, modalities=contract.MODALITIES)
    base.update(kw)
    return ModelInfo(**base)


def test_import_without_torch():
    code = "import sys; sys.modules['torch'] = None; import omniunet_edge, omniunet_edge.contract; print('ok')"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


def test_logits_shape_rounds_up():
    assert contract.logits_shape(720, 900, 8) == (1, 8, 180, 225)
    assert contract.logits_shape(360, 450, 8) == (1, 8, 90, 113)


def test_metadata_round_trip():
    info = _info(untrained=True, checkpoint_sha256="ab" * 32, exporter="x", opset=20)
    assert ModelInfo.from_metadata(info.to_metadata()) == info


def test_missing_metadata_is_not_an_omniunet():
    with pytest.raises(ModelError, match="not an OmniUnet export"):
        ModelInfo.from_metadata({})


def test_unknown_contract_version():
    meta = _info().to_metadata() | {contract.KEY_CONTRACT: "99"}
    with pytest.raises(ModelError, match="contract version 99"):
        ModelInfo.from_metadata(meta)


@pytest.mark.parametrize("key,value", [(contract.KEY_INPUT_SIZE, "[720]"), (contract.KEY_CLASSES, "{"),
                                       (contract.KEY_MODALITIES, '["depth"]')])
def test_malformed_metadata(key, value):
    with pytest.raises(ModelError):
        ModelInfo.from_metadata(_info().to_metadata() | {key: value})


def test_parse_class_file(tmp_path):
    f = tmp_path / "c.txt"
    f.write_text("0 void 0 0 0\n\n# comment\n1 sand 192 64 0 10\n")
    classes = parse_class_file(f)
    assert classes[0].cost is None and classes[1].cost == 10.0 and classes[1].color == (192, 64, 0)


@pytest.mark.parametrize("text,match", [("0 void 0 0\n", "expected"), ("1 a 0 0 0\n", "indices"),
                                        ("0 a 0 0 300\n", "0..255"), ("0 a x 0 0\n", "invalid literal")])
def test_bad_class_file(tmp_path, text, match):
    f = tmp_path / "c.txt"
    f.write_text(text)
    with pytest.raises(ValueError, match=match):
        parse_class_file(f)
