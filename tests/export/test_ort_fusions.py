"""ONNX Runtime's own graph work on an export (omniunet_export.ort_fusions): the transformer
optimizer's swin fusions and the saved optimised graph keep the contract and the labels; the
keep rule needs verification and a win in every round. No timing is asserted."""

from __future__ import annotations

import numpy as np

from omniunet_edge import contract
from omniunet_edge.backends.onnxrt import OnnxRuntimeBackend
from omniunet_edge.backends.parity import parity
from omniunet_export import ort_fusions


def test_the_swin_optimizer_keeps_the_contract_and_the_maps(small_onnx, tmp_path):
    out, fused = ort_fusions.swin_optimized(small_onnx, tmp_path / "swin.onnx")
    assert fused.get("LayerNormalization", 0) > 0  # it found the encoder's LayerNorms
    fused_backend = OnnxRuntimeBackend(out, "cpu")  # metadata and signature kept, else ModelError
    plain = OnnxRuntimeBackend(small_onnx, "cpu")
    assert fused_backend.info.to_metadata() == plain.info.to_metadata()
    assert parity(fused_backend, plain, seeds=(0, 1)).passed


def test_measure_reports_every_variant_and_keeps_by_the_rule(small_onnx, tmp_path):
    figures = ort_fusions.measure(small_onnx, runs=2, threads=1, work=tmp_path)
    assert list(figures) == ["export", "ort-basic", "ort-extended", "ort-all-saved", "swin-optimizer"]
    assert figures["export"]["vs_export"] == 1.0 and not figures["export"]["keep"]
    for f in figures.values():
        assert f["within_verification"] and f["label_agreement"] >= contract.PARITY_MIN_AGREEMENT
        assert len(f["runs_ms"]) == 2
        assert f["keep"] == (f["faster_every_round"] and f["within_verification"])
    assert figures["swin-optimizer"]["nodes_fused"] and (tmp_path / "ort_all_saved.onnx").is_file()
    assert np.isfinite(figures["export"]["median_ms"]) and figures["export"]["median_ms"] > 0
