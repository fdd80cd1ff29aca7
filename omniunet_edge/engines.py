"""Prebuilt TensorRT engines: ONNX Runtime EP-context models, and the record of each build.

A TensorRT engine takes minutes to build on a Jetson. ``omniunet-serve --prebuild`` builds it
once and has ONNX Runtime dump an *EP-context model*: an ONNX file whose one ``EPContext``
node holds the engine (embed mode 1), so a later session loads it in seconds instead of
building. It is keyed like the engine cache (model sha256, TensorRT version, the precision
options), and a JSON record beside it says what it was built from, with the model's
contract metadata (an EP-context model does not carry it) and how long the build took.

At load the runtime takes the EP-context model when its record matches the model file, the
TensorRT version and the options; otherwise it says in one log line why (stale) and builds
normally. Option names are those of ONNX Runtime's TensorRT provider,
``include/onnxruntime/core/providers/tensorrt/tensorrt_provider_options.h``
(``trt_dump_ep_context_model``, ``trt_ep_context_file_path``, ``trt_ep_context_embed_mode``;
in the header since 1.17, read at the pinned 1.32).

What ran where: the key, record and staleness logic and the option dicts are tested on CPU;
a TensorRT session dumping or loading an EP-context model has not run (no GPU here).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from .errors import ModelError
from .onnxfile import metadata

log = logging.getLogger(__name__)

#: File names inside one key's folder.
CONTEXT_MODEL = "omniunet_ctx.onnx"
RECORD = "build.json"
RECORD_VERSION = 1
#: Seconds between "still building" lines while an engine builds.
BUILD_HEARTBEAT_S = 30.0


def ep_context_options(context_path: Path) -> dict[str, str]:
    """Provider options that make a TensorRT session dump its engine as an EP-context
    model at ``context_path``, the engine embedded (no side file to lose)."""
    return {
        "trt_dump_ep_context_model": "1",
        "trt_ep_context_file_path": str(context_path),
        "trt_ep_context_embed_mode": "1",
    }


@dataclass(frozen=True)
class BuildRecord:
    """What one prebuilt EP-context model was built from."""

    model_sha256: str
    trt_version: str | None
    options: tuple[str, ...]  # the precision options of the cache key
    metadata: Mapping[str, str]  # the source model's contract metadata
    build_s: float
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))

    def to_json(self) -> str:
        return json.dumps({"version": RECORD_VERSION, "model_sha256": self.model_sha256,
                           "trt_version": self.trt_version, "options": list(self.options),
                           "metadata": dict(self.metadata), "build_s": self.build_s, "created": self.created},
                          indent=2) + "\n"

    @classmethod
    def load(cls, path: Path) -> BuildRecord | None:
        """The record at ``path``; None where it is missing or unreadable (a stale record
        is the caller's to judge)."""
        try:
            d = json.loads(path.read_text())
            if d.get("version") != RECORD_VERSION:
                return None
            return cls(str(d["model_sha256"]), d["trt_version"], tuple(str(o) for o in d["options"]),
                       {str(k): str(v) for k, v in d["metadata"].items()}, float(d["build_s"]), str(d["created"]))
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None


@dataclass(frozen=True)
class PrebuiltEngine:
    """One key's folder of the engine cache: the EP-context model and its record."""

    folder: Path

    @property
    def context_model(self) -> Path:
        return self.folder / CONTEXT_MODEL

    @property
    def record_path(self) -> Path:
        return self.folder / RECORD

    def record(self) -> BuildRecord | None:
        return BuildRecord.load(self.record_path)

    def stale_reason(self, model_sha256: str, trt_version: str | None, options: tuple[str, ...]) -> str | None:
        """Why this prebuilt engine cannot serve the model, or None when it can."""
        if not self.context_model.is_file():
            return f"no EP-context model at {self.context_model}"
        rec = self.record()
        if rec is None:
            return f"no readable build record at {self.record_path}"
        if rec.model_sha256 != model_sha256:
            return "it was built from another model file"
        if rec.trt_version != trt_version:
            return f"it was built with TensorRT {rec.trt_version}, this is {trt_version}"
        if tuple(rec.options) != tuple(options):
            return f"it was built with options {list(rec.options)}, these are {list(options)}"
        return None

    def write_record(self, record: BuildRecord) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.record_path.with_name(f".{RECORD}.{os.getpid()}")
        tmp.write_text(record.to_json())
        os.replace(tmp, self.record_path)

    def last_build_s(self) -> float | None:
        rec = self.record()
        return rec.build_s if rec is not None else None


def choose_model_file(model: Path, engine: PrebuiltEngine, model_sha256: str, trt_version: str | None,
                      options: tuple[str, ...]) -> tuple[Path, Mapping[str, str] | None]:
    """The file a TensorRT session should load: the prebuilt EP-context model when it is
    valid (with the source model's metadata from its record), else the model itself (and
    None), with one log line saying why the prebuilt one was not used."""
    reason = engine.stale_reason(model_sha256, trt_version, options)
    if reason is None:
        rec = engine.record()
        assert rec is not None
        log.info("loading the prebuilt TensorRT engine %s (built in %.0f s on %s)", engine.context_model,
                 rec.build_s, rec.created)
        return engine.context_model, rec.metadata
    if engine.context_model.exists() or engine.record_path.exists():
        log.warning("prebuilt TensorRT engine in %s is stale (%s): building the engine normally", engine.folder, reason)
    return model, None


@contextmanager
def build_watch(what: str, last_s: float | None, heartbeat_s: float = BUILD_HEARTBEAT_S) -> Iterator[dict]:
    """Say that a long build starts (and how long the last one took on this device), say
    every ``heartbeat_s`` that it is still going, and how long it took. Yields a dict whose
    ``"seconds"`` holds the duration afterwards."""
    t0 = time.perf_counter()
    last = f"; the last build on this device took {last_s:.0f} s" if last_s else "; no earlier build recorded"
    log.warning("building %s (minutes on a Jetson%s)", what, last)
    done = threading.Event()

    def beat() -> None:
        while not done.wait(heartbeat_s):
            log.warning("still building %s: %.0f s so far", what, time.perf_counter() - t0)

    t = threading.Thread(target=beat, name="omniunet-build-watch", daemon=True)
    t.start()
    out: dict = {}
    try:
        yield out
    finally:
        done.set()
        t.join(timeout=1.0)
        out["seconds"] = time.perf_counter() - t0
        log.warning("built %s in %.0f s", what, out["seconds"])


def read_metadata(path: Path) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file, read without loading the graph
    (:func:`omniunet_edge.onnxfile.metadata`): the TensorRT options depend on the model's
    precision, and must be set before a session exists.

    Raises:
        ModelError: not a protobuf this can walk (a corrupt or foreign file).
    """
    try:
        return metadata(path)
    except (OSError, ValueError) as exc:
        raise ModelError(f"cannot read the metadata of {path}: {exc}") from None
