"""The model cache: where it is, and that a large one says so."""

from __future__ import annotations

import logging

from omniunet_edge import cache


def test_paths_follow_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "c"))
    assert cache.untrained_model_path(720, 900) == tmp_path / "c" / "models" / "omniunet_untrained_720x900.onnx"
    assert cache.small_model_path(72, 104).parent == cache.models_dir() == tmp_path / "c" / "models"
    assert cache.tensorrt_dir() == tmp_path / "c" / "tensorrt"
    assert cache.checkpoint_model_path("ab" * 32, 8, 9).name == "abababababababab_8x9.onnx"
    monkeypatch.delenv("OMNIUNET_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache.default_cache_dir() == tmp_path / "x" / "omniunet-edge"


def test_a_large_cache_says_how_to_clean_it(tmp_path, caplog):
    (tmp_path / "a.onnx").write_bytes(b"\0" * 3000)
    (tmp_path / "b.onnx").write_bytes(b"\0" * 3000)
    assert cache.cache_bytes(tmp_path) == 6000 and cache.cache_bytes(tmp_path / "none") == 0
    with caplog.at_level(logging.WARNING, logger="omniunet_edge.cache"):
        assert not cache.warn_if_large(tmp_path, limit=10_000)
        assert cache.warn_if_large(tmp_path, limit=5_000)
    assert len(caplog.records) == 1 and f"rm {tmp_path}/*.onnx" in caplog.records[0].getMessage()
