"""The torch-free side of the contract."""

from __future__ import annotations

import json
import re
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


def test_public_api_without_torch():
    """The rover's import line: the whole runtime and every wing, with torch unimportable."""
    code = ("import sys; sys.modules['torch'] = None\n"
            "from omniunet_edge import Segmenter, Segmentation, Calibration, OmniUnetError, MARTA\n"
            "import omniunet_edge, omniunet_edge.eval.report, omniunet_edge.eval.figure, omniunet_edge.serve.server\n"
            "import omniunet_edge.serve.client, omniunet_edge.ros.messages, omniunet_edge.cli.segment\n"
            "import omniunet_edge.cli.eval, omniunet_edge.cli.serve\n"
            "assert set(omniunet_edge.__all__) >= {'Segmenter', 'Segmentation', 'Calibration', 'OmniUnetError'}\n"
            "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
            "print(Segmenter.__module__, Segmentation.__module__, MARTA.output_size)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "omniunet_edge.segmenter omniunet_edge.result (720, 900)"


def test_core_never_imports_a_wing():
    """The core modules (the top level of omniunet_edge) import no wing, so the rover needs none."""
    import ast
    from pathlib import Path

    import omniunet_edge

    root = Path(omniunet_edge.__file__).parent
    wings = {"eval", "serve", "ros", "cli"}
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                assert node.module.split(".")[0] not in wings, f"{path.name} imports .{node.module}"
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("omniunet_edge."):
                assert node.module.split(".")[1] not in wings, f"{path.name} imports {node.module}"


def test_metadata_crop_must_keep_the_model_width():
    assert _info(crop=(200, 1100)).to_metadata()[contract.KEY_REGISTRATION_CROP] == '{"columns": [200, 1100]}'
    assert ModelInfo.from_metadata(_info(crop=None).to_metadata()).crop is None
    with pytest.raises(ModelError, match="does not keep 900 columns"):
        _info(crop=(0, 104)).validate()


def test_logits_shape_rounds_up():
    assert contract.logits_shape(720, 900, 8) == (1, 8, 180, 225)
    assert contract.logits_shape(360, 450, 8) == (1, 8, 90, 113)


def test_metadata_round_trip():
    info = _info(untrained=True, checkpoint_sha256="ab" * 32, exporter="x", opset=20)
    assert ModelInfo.from_metadata(info.to_metadata()) == info


def test_refused_engines_round_trip_and_are_checked():
    """The engines an export's gate refused travel in the file; only known ones, as a list."""
    info = _info(precision="int8", refused_engines=("openvino",))
    meta = info.to_metadata()
    assert meta[contract.KEY_REFUSED_ENGINES] == '["openvino"]' and ModelInfo.from_metadata(meta) == info
    assert contract.KEY_REFUSED_ENGINES not in _info().to_metadata()  # none refused: no key, as before
    assert ModelInfo.from_metadata(_info().to_metadata()).refused_engines == ()
    for bad, what in (('["tensorrt"]', "names unknown engines ['tensorrt']"), ('"openvino"', "unknown engines"),
                      ("5", "malformed OmniUnet metadata: TypeError"), ("[", "malformed OmniUnet metadata")):
        with pytest.raises(ModelError, match=re.escape(what)):
            ModelInfo.from_metadata(_info().to_metadata() | {contract.KEY_REFUSED_ENGINES: bad})


_HUGE = "x" * 10_000_000


@pytest.mark.parametrize("key,value", [
    (contract.KEY_REFUSED_ENGINES, json.dumps([_HUGE])),
    (contract.KEY_REFUSED_ENGINES, json.dumps(["tensorrt"] * 1_000_000)),
    (contract.KEY_PRECISION, _HUGE),
    (contract.KEY_CONTRACT, _HUGE),
    (contract.KEY_UNTRAINED, _HUGE),
    (contract.KEY_MODALITIES, json.dumps(["rgb", _HUGE])),
    (contract.KEY_REGISTRATION_CROP, json.dumps({"columns": [_HUGE, 1]})),
    (_HUGE, "1"),  # a foreign file's own key, quoted where the contract's keys are missing
])
def test_a_huge_metadata_value_gives_a_short_message(key, value):
    """10 MB in one metadata entry: the refusal quotes at most 200 characters of it (and says
    how long it was), still names what is wrong, on one line under 1 KB."""
    meta = _info().to_metadata() | {key: value}
    if key == _HUGE:
        meta = {key: value}
    with pytest.raises(ModelError) as err:
        ModelInfo.from_metadata(meta)
    msg = str(err.value)
    assert len(msg) < 1024 and "\n" not in msg, msg[:2000]
    assert (key if key != _HUGE else "not an OmniUnet export") in msg
    assert re.search(r"\.\.\. \(\d+ chars\)", msg), msg


def test_quoted_bounds_a_value():
    from omniunet_edge.errors import quoted

    assert quoted("ab") == "'ab'" and quoted([1, 2]) == "[1, 2]"
    assert quoted("x" * 1000) == "'" + "x" * 199 + "... (1002 chars)"


def test_one_owner_of_the_agreement_targets():
    from omniunet_edge.backends.parity import REDUCED_MIN_AGREEMENT
    from omniunet_edge.check.verdict import MIN_AGREEMENT

    assert MIN_AGREEMENT is contract.MIN_AGREEMENT and REDUCED_MIN_AGREEMENT == contract.MIN_AGREEMENT["fp16"]
    assert contract.MIN_AGREEMENT == {"fp32": contract.PARITY_MIN_AGREEMENT, "fp16": 0.995, "int8": 0.99}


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
