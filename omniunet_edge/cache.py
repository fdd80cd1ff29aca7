"""The per-user cache: cached untrained exports, TensorRT engines and OpenVINO's compiled models.

The one owner of the cache paths; it only finds files: the CLIs that ask for the untrained
default model make it (:func:`omniunet_edge.cli.common.default_model`). ``$OMNIUNET_CACHE``
moves the whole cache; otherwise it is ``$XDG_CACHE_HOME/omniunet-edge`` or
``~/.cache/omniunet-edge``. Each untrained export is about 420 MB at 720x900; delete
``models/`` (or the whole folder) to reclaim the space: it is rebuilt on next use.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .contract import DEFAULT_HEIGHT, DEFAULT_WIDTH

log = logging.getLogger(__name__)

#: Above this many bytes of cached models, making another one says how to reclaim space.
CACHE_WARN_BYTES = 1 << 30


def default_cache_dir() -> Path:
    """Per-user cache: $OMNIUNET_CACHE, else $XDG_CACHE_HOME/omniunet-edge, else ~/.cache/omniunet-edge."""
    if os.environ.get("OMNIUNET_CACHE"):
        return Path(os.environ["OMNIUNET_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "omniunet-edge"


def models_dir() -> Path:
    """Where cached exports live."""
    return default_cache_dir() / "models"


def tensorrt_dir() -> Path:
    """Where TensorRT engine and timing caches live."""
    return default_cache_dir() / "tensorrt"


def openvino_dir() -> Path:
    """Where ONNX Runtime's OpenVINO provider caches its compiled models (OpenVINO keys them)."""
    return default_cache_dir() / "openvino"


def untrained_model_path(height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH) -> Path:
    """The cached untrained export of the published architecture at one size."""
    return models_dir() / f"omniunet_untrained_{height}x{width}.onnx"


def small_model_path(height: int, width: int) -> Path:
    """The cached untrained export of the reduced test architecture (``sample.SMALL_ARCHITECTURE``)."""
    return models_dir() / f"omniunet_small_untrained_{height}x{width}.onnx"


def checkpoint_model_path(checkpoint_sha256: str, height: int, width: int) -> Path:
    """The cached export of one checkpoint at one size."""
    return models_dir() / f"{checkpoint_sha256[:16]}_{height}x{width}.onnx"


def cache_bytes(folder: Path | None = None) -> int:
    """Bytes of the regular files under ``folder`` (default the whole cache)."""
    root = folder or default_cache_dir()
    if not root.is_dir():
        return 0
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and not p.is_symlink())


def warn_if_large(folder: Path | None = None, limit: int = CACHE_WARN_BYTES) -> bool:
    """Log how big the model cache has grown and how to clean it, once it is over ``limit``."""
    folder = folder or models_dir()
    size = cache_bytes(folder)
    if size > limit:
        log.warning("the model cache %s holds %.1f GB; delete the files you no longer need (rm %s/*.onnx):"
                    " an untrained export is rebuilt on next use", folder, size / 1e9, folder)
        return True
    return False
