"""The ONNX contract between ``omniunet-export`` and the runtime.

This module is the single owner of everything both sides must agree on: graph input and
output names, shapes and dtypes, the metadata keys stored in ``metadata_props``, the default
class table, and the normalisation and registration constants. The exporter writes models
with it, the runtime reads them with it; nothing else hard-codes these values.

Contract version 1:

============== ======= ====================== =============================================
name           dtype   shape                  meaning
============== ======= ====================== =============================================
``image``      float32 ``(1, 5, H, W)``       R, G, B, D, T, each normalised to [0, 1]
``modalities`` float32 ``(3,)``               token weights for RGB, depth, thermal
``logits``     float32 ``(1, C, ⌈H/4⌉, ⌈W/4⌉)`` raw decoder output
``labels``     uint8   ``(1, H, W)``          argmax after bicubic resize to (H, W)
``confidence`` float32 ``(1, H, W)``          max softmax probability after the resize
============== ======= ====================== =============================================

Long because it is the whole contract (names, shapes, metadata, class table,
their parsing and validation): splitting it would give the contract two owners.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .errors import ModelError, one_line, quoted

CONTRACT_VERSION = 1
PRODUCER_NAME = "omniunet-export"

INPUT_IMAGE = "image"
INPUT_MODALITIES = "modalities"
OUTPUT_LOGITS = "logits"
OUTPUT_LABELS = "labels"
OUTPUT_CONFIDENCE = "confidence"
INPUT_NAMES = (INPUT_IMAGE, INPUT_MODALITIES)
OUTPUT_NAMES = (OUTPUT_LOGITS, OUTPUT_LABELS, OUTPUT_CONFIDENCE)
#: Two implementations of one graph agree (the export's ONNX Runtime against PyTorch; another
#: engine against ONNX Runtime's CPU provider) when every logit is within
#: PARITY_ATOL + PARITY_RTOL * |reference| and at least PARITY_MIN_AGREEMENT of the labels are equal.
PARITY_ATOL = 1e-3
PARITY_RTOL = 1e-3
PARITY_MIN_AGREEMENT = 0.999
#: Minimum mean label agreement with the FP32 graph on held-out frames, by the precision of
#: the graph judged: the export's gates (INT8 99 %, FP16 99.5 %), ``omniunet-check``'s verdict
#: (FP32 against itself: the export's own verification, 99.9 %), and the gate of an engine
#: that runs a graph at a reduced precision or with its own INT8 kernels against ONNX
#: Runtime's CPU provider (``backends.parity``: the FP16 figure). The one owner of these.
MIN_AGREEMENT = {"fp32": PARITY_MIN_AGREEMENT, "fp16": 0.995, "int8": 0.99}

CHANNELS = ("R", "G", "B", "D", "T")
#: The three sensors, in the order of the ``modalities`` input.
MODALITIES = ("rgb", "depth", "thermal")
#: Input channels each sensor occupies in ``image``.
MODALITY_CHANNELS = {"rgb": (0, 1, 2), "depth": (3,), "thermal": (4,)}

#: The size the published network was trained and evaluated at (H, W).
DEFAULT_HEIGHT = 720
DEFAULT_WIDTH = 900
#: The decoder's output stride.
OUTPUT_STRIDE = 4
#: ONNX opset the exporter writes unless told otherwise.
DEFAULT_OPSET = 20

# Metadata keys (ONNX metadata_props). Values are strings; structured values are JSON.
KEY_CONTRACT = "omniunet.contract_version"
KEY_CLASSES = "omniunet.classes"
KEY_INPUT_SIZE = "omniunet.input_size"
KEY_MODALITIES = "omniunet.modalities"
KEY_NORMALISATION = "omniunet.normalisation"
KEY_REGISTRATION_CROP = "omniunet.registration_crop"
KEY_UNTRAINED = "omniunet.untrained"
KEY_CHECKPOINT_SHA256 = "omniunet.checkpoint_sha256"
KEY_EXPORTER = "omniunet.exporter"
KEY_OPSET = "omniunet.opset"
KEY_PRECISION = "omniunet.precision"
KEY_ARCHITECTURE = "omniunet.architecture"
KEY_REFUSED_ENGINES = "omniunet.refused_engines"
#: The frames the export recorded beside the model (:mod:`omniunet_edge.recorded`): a JSON
#: object ``{"file", "sha256", "frames", "source"}`` (``ModelInfo.evidence``).
KEY_EVIDENCE = "omniunet.evidence"
#: The fields of ``omniunet.evidence``, and the most frames an export records.
EVIDENCE_FIELDS = ("file", "sha256", "frames", "source")
EVIDENCE_MAX_FRAMES = 4
#: The confidence fit of ``omniunet-eval --fit-confidence`` (:class:`ConfidenceFit`, JSON).
KEY_CONFIDENCE_FIT = "omniunet.confidence_fit"
#: Temperatures a fit may store (outside: refused as corrupt), and its JSON object's fields.
TEMPERATURE_RANGE = (0.05, 20.0)
CONFIDENCE_FIT_FIELDS = ("temperature", "unknown_below", "ood_features", "ood_mean", "ood_std", "ood_threshold",
                         "frames", "pixels")
#: The per-frame statistics of the out-of-distribution score, in their order (the input's,
#: then the logits'; per class ``logit_mean_<i>`` and ``logit_std_<i>``): :mod:`confidence` computes them.
OOD_INPUT_FEATURES = ("rgb_mean", "rgb_sharpness", "depth_holes", "thermal_mean", "thermal_std")
OOD_LOGIT_FEATURES = ("energy", "confidence_mean", "max_logit")


def ood_feature_names(n_classes: int) -> tuple[str, ...]:
    """The names of :data:`OOD_INPUT_FEATURES`, :data:`OOD_LOGIT_FEATURES` and the per-class
    logit statistics of a model of ``n_classes``, in the order of the score's vector."""
    return (*OOD_INPUT_FEATURES, *OOD_LOGIT_FEATURES, *(f"logit_mean_{i}" for i in range(n_classes)),
            *(f"logit_std_{i}" for i in range(n_classes)))


@dataclass(frozen=True)
class ConfidenceFit:
    """What ``omniunet-eval --fit-confidence`` measured on a labelled set (:mod:`confidence`
    uses it): the temperature dividing the logits, the calibrated confidence below which a
    pixel is unknown, and the per-frame statistics (mean, std) the out-of-distribution score
    compares a frame with, and the score above which a frame is out of distribution."""

    temperature: float
    unknown_below: float
    ood_features: tuple[str, ...]
    ood_mean: tuple[float, ...]
    ood_std: tuple[float, ...]
    ood_threshold: float
    frames: int
    pixels: int

    def to_json(self) -> str:
        return json.dumps({k: list(v) if isinstance(v, tuple) else v
                           for k, v in ((f, getattr(self, f)) for f in CONFIDENCE_FIT_FIELDS)})

    @classmethod
    def from_json(cls, text: str) -> ConfidenceFit:
        """Raises: ValueError, KeyError, TypeError (read as malformed metadata)."""
        d = json.loads(text)
        if not isinstance(d, dict) or sorted(d) != sorted(CONFIDENCE_FIT_FIELDS):
            raise ValueError(f"{KEY_CONFIDENCE_FIT} must be an object with exactly {', '.join(CONFIDENCE_FIT_FIELDS)},"
                             f" got {quoted(d)}")
        return cls(temperature=d["temperature"], unknown_below=d["unknown_below"],
                   ood_features=tuple(d["ood_features"]), ood_mean=tuple(d["ood_mean"]), ood_std=tuple(d["ood_std"]),
                   ood_threshold=d["ood_threshold"], frames=d["frames"], pixels=d["pixels"])

    def validate(self, n_classes: int) -> None:
        """Fail closed: every value in its range, the statistics those of this runtime for a
        model of ``n_classes``.

        Raises:
            ModelError: naming the field.
        """
        def number(v: object) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        lo, hi = TEMPERATURE_RANGE
        if not number(self.temperature) or not lo <= self.temperature <= hi:
            raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} temperature must be a number in [{lo}, {hi}],"
                             f" got {quoted(self.temperature)}")
        if not number(self.unknown_below) or not 0.0 <= self.unknown_below <= 1.0:
            raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} unknown_below must be a number in [0, 1],"
                             f" got {quoted(self.unknown_below)}")
        names = ood_feature_names(n_classes)
        if self.ood_features != names:
            raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} ood_features {quoted(list(self.ood_features))} are not"
                             f" this runtime's statistics for {n_classes} classes {quoted(list(names))}")
        if len(self.ood_mean) != len(names) or not all(number(v) for v in self.ood_mean):
            raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} ood_mean must be {len(names)} finite numbers,"
                             f" got {quoted(list(self.ood_mean))}")
        if len(self.ood_std) != len(names) or not all(number(v) and v > 0 for v in self.ood_std):
            raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} ood_std must be {len(names)} finite numbers > 0,"
                             f" got {quoted(list(self.ood_std))}")
        if not number(self.ood_threshold) or self.ood_threshold <= 0:
            raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} ood_threshold must be a finite number > 0,"
                             f" got {quoted(self.ood_threshold)}")
        for name in ("frames", "pixels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ModelError(f"metadata {KEY_CONFIDENCE_FIT} {name} must be an integer >= 1, got {quoted(v)}")


#: Engines the export can measure a lowered graph on and refuse (``ModelInfo.refused_engines``).
ENGINES = ("onnxruntime", "openvino")
PRECISIONS = ("fp32", "fp16", "int8")
REQUIRED_KEYS = (
    KEY_CONTRACT,
    KEY_CLASSES,
    KEY_INPUT_SIZE,
    KEY_MODALITIES,
    KEY_NORMALISATION,
    KEY_REGISTRATION_CROP,
    KEY_UNTRAINED,
)


@dataclass(frozen=True)
class TerrainClass:
    """One output class: its index, name, display colour (RGB) and traversal cost."""

    index: int
    name: str
    color: tuple[int, int, int]
    cost: float | None = None


#: The BASEPROD table of the published code (pipeline.md). The paper calls 5 "Gravel"
#: and 7 "Bush".
BASEPROD_CLASSES: tuple[TerrainClass, ...] = (
    TerrainClass(0, "Void", (0, 0, 0), 0),
    TerrainClass(1, "Compact", (234, 182, 118), 20),
    TerrainClass(2, "Grass", (91, 159, 74), 30),
    TerrainClass(3, "Bedrock", (139, 128, 0), 50),
    TerrainClass(4, "Sandy", (192, 64, 0), 10),
    TerrainClass(5, "Pebble", (115, 147, 179), 50),
    TerrainClass(6, "Rock", (229, 228, 226), 50),
    TerrainClass(7, "Vegetation", (116, 216, 16), 254),
)


@dataclass(frozen=True)
class Normalisation:
    """How raw sensor values become the network's [0, 1] channels (pipeline.md)."""

    rgb_scale: float = 255.0
    depth_clamp: tuple[float, float] = (0.0, 10.0)
    thermal_clamp: tuple[float, float] = (0.0, 50.0)
    per_image_minmax: bool = True

    def to_json(self) -> str:
        return json.dumps(
            {
                "channels": list(CHANNELS),
                "rgb_scale": self.rgb_scale,
                "depth_clamp_m": list(self.depth_clamp),
                "thermal_clamp_c": list(self.thermal_clamp),
                "per_image_minmax": self.per_image_minmax,
            }
        )

    @classmethod
    def from_json(cls, text: str) -> Normalisation:
        d = json.loads(text)
        return cls(
            rgb_scale=float(d["rgb_scale"]),
            depth_clamp=(float(d["depth_clamp_m"][0]), float(d["depth_clamp_m"][1])),
            thermal_clamp=(float(d["thermal_clamp_c"][0]), float(d["thermal_clamp_c"][1])),
            per_image_minmax=bool(d["per_image_minmax"]),
        )


def logits_shape(height: int, width: int, n_classes: int) -> tuple[int, int, int, int]:
    """Shape of the ``logits`` output for an input of ``(height, width)``."""
    return (1, n_classes, math.ceil(height / OUTPUT_STRIDE), math.ceil(width / OUTPUT_STRIDE))


def io_signature(height: int, width: int, n_classes: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Name -> (numpy dtype name, shape) of every graph input and output."""
    return {
        INPUT_IMAGE: ("float32", (1, len(CHANNELS), height, width)),
        INPUT_MODALITIES: ("float32", (len(MODALITIES),)),
        OUTPUT_LOGITS: ("float32", logits_shape(height, width, n_classes)),
        OUTPUT_LABELS: ("uint8", (1, height, width)),
        OUTPUT_CONFIDENCE: ("float32", (1, height, width)),
    }


_SHA_SEEN: dict[tuple, str] = {}


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file: the ``checkpoint_sha256`` metadata, and the key of engine caches.

    Within one process a file hashed before is not read again while its device, inode, size
    and modification time are those it had (a load of the published network hashes its
    420 MB twice: the backend choice's record and OpenVINO's verified compile)."""
    p = Path(path)
    with p.open("rb") as f:
        st = os.fstat(f.fileno())
        key = (str(p.resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        if key in _SHA_SEEN:
            return _SHA_SEEN[key]
        digest = hashlib.sha256()
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    if len(_SHA_SEEN) > 64:
        _SHA_SEEN.clear()
    _SHA_SEEN[key] = digest.hexdigest()
    return _SHA_SEEN[key]


def parse_class_file(path: str | Path) -> tuple[TerrainClass, ...]:
    """Read the published class-file format, one class a line: ``index name r g b [cost]``.

    Blank lines and lines starting with ``#`` are skipped. Indices must run 0..C-1.

    Raises:
        ValueError: a line does not follow the format, or the indices are not 0..C-1.
    """
    classes = []
    for lineno, raw in enumerate(Path(path).read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) not in (5, 6):
            raise ValueError(
                f"{path}:{lineno}: expected 'index name r g b [cost]', got {raw!r}"
            )
        try:
            index = int(parts[0])
            color = (int(parts[2]), int(parts[3]), int(parts[4]))
            cost = float(parts[5]) if len(parts) == 6 else None
        except ValueError as exc:
            raise ValueError(f"{path}:{lineno}: {exc} in {raw!r}") from None
        if not all(0 <= c <= 255 for c in color):
            raise ValueError(f"{path}:{lineno}: colour components must be 0..255, got {color}")
        classes.append(TerrainClass(index, parts[1], color, cost))
    indices = [c.index for c in classes]
    if indices != list(range(len(classes))):
        raise ValueError(f"{path}: class indices must be 0..{len(classes) - 1} in order, got {indices}")
    return tuple(classes)


def _crop(cols: object) -> tuple[int, int]:
    if (not isinstance(cols, list) or len(cols) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in cols)):
        raise ValueError(f"{KEY_REGISTRATION_CROP} columns must be two integers or null, got {quoted(cols)}")
    return cols[0], cols[1]


def _classes_to_json(classes: Sequence[TerrainClass]) -> str:
    return json.dumps(
        [{"index": c.index, "name": c.name, "color": list(c.color), "cost": c.cost} for c in classes]
    )


def _classes_from_json(text: str) -> tuple[TerrainClass, ...]:
    return tuple(
        TerrainClass(int(d["index"]), str(d["name"]), tuple(int(v) for v in d["color"]), d["cost"])
        for d in json.loads(text)
    )


@dataclass(frozen=True)
class ModelInfo:
    """What the contract metadata of one exported model says."""

    contract_version: int
    height: int
    width: int
    classes: tuple[TerrainClass, ...]
    modalities: tuple[str, ...]
    normalisation: Normalisation = field(default_factory=Normalisation)
    #: Columns of the depth grid the rig's crop keeps (``frame[:, c0:c1]``), as exported;
    #: None where the export was made for no known rig. The runtime compares it with the
    #: calibration it is given (the rig itself is :mod:`calibration`'s).
    crop: tuple[int, int] | None = None
    untrained: bool = False
    checkpoint_sha256: str | None = None
    exporter: str | None = None
    opset: int | None = None
    #: Numeric precision of the graph's weights and arithmetic.
    precision: str = "fp32"
    #: Network hyper-parameters (embed_dim, depths, num_heads, window_size, mlp_ratio).
    architecture: Mapping[str, object] | None = None
    #: Engines (:data:`ENGINES`) on which the export measured this graph below its precision's
    #: gate (an INT8 graph runs each engine's own integer kernels): the runtime does not run
    #: it on them.
    refused_engines: tuple[str, ...] = ()
    #: The frames the export recorded beside the model, on which ``device="auto"`` judges
    #: reduced precisions and other engines (:mod:`omniunet_edge.recorded`): ``file`` (a name
    #: in the model's folder), its ``sha256``, the number of ``frames`` and their ``source``;
    #: None where the export recorded none.
    evidence: Mapping[str, object] | None = None
    #: The confidence fit (``omniunet-eval --fit-confidence``); None where the model has none
    #: (its confidence is then the graph's raw max-softmax).
    confidence_fit: ConfidenceFit | None = None

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    def to_metadata(self) -> dict[str, str]:
        """The ``metadata_props`` entries that describe this model."""
        meta = {
            KEY_CONTRACT: str(self.contract_version),
            KEY_CLASSES: _classes_to_json(self.classes),
            KEY_INPUT_SIZE: json.dumps([self.height, self.width]),
            KEY_MODALITIES: json.dumps(list(self.modalities)),
            KEY_NORMALISATION: self.normalisation.to_json(),
            KEY_REGISTRATION_CROP: json.dumps({"columns": None if self.crop is None else list(self.crop)}),
            KEY_UNTRAINED: "true" if self.untrained else "false",
            KEY_PRECISION: self.precision,
        }
        if self.architecture is not None:
            meta[KEY_ARCHITECTURE] = json.dumps(dict(self.architecture))
        if self.checkpoint_sha256 is not None:
            meta[KEY_CHECKPOINT_SHA256] = self.checkpoint_sha256
        if self.exporter is not None:
            meta[KEY_EXPORTER] = self.exporter
        if self.opset is not None:
            meta[KEY_OPSET] = str(self.opset)
        if self.refused_engines:
            meta[KEY_REFUSED_ENGINES] = json.dumps(list(self.refused_engines))
        if self.evidence is not None:
            meta[KEY_EVIDENCE] = json.dumps(dict(self.evidence))
        if self.confidence_fit is not None:
            meta[KEY_CONFIDENCE_FIT] = self.confidence_fit.to_json()
        return meta

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str]) -> ModelInfo:
        """Parse ``metadata_props``.

        Raises:
            ModelError: a key is missing or malformed, or the contract version is unknown.
        """
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise ModelError(
                f"not an OmniUnet export: metadata lacks {', '.join(missing)}"
                f" (has {quoted(sorted(meta)) if meta else 'no metadata'})"
            )
        try:
            version = int(meta[KEY_CONTRACT])
        except (TypeError, ValueError):
            raise ModelError(f"metadata {KEY_CONTRACT} must be an integer, got {quoted(meta[KEY_CONTRACT])}") from None
        if version != CONTRACT_VERSION:
            raise ModelError(
                f"model uses OmniUnet contract version {version}; this runtime reads version"
                f" {CONTRACT_VERSION}. Re-export the model with a matching omniunet-export."
            )
        try:
            height, width = (int(v) for v in json.loads(meta[KEY_INPUT_SIZE]))
            modalities = tuple(str(m) for m in json.loads(meta[KEY_MODALITIES]))
            crop_cols = json.loads(meta[KEY_REGISTRATION_CROP])["columns"]
            info = cls(
                contract_version=version,
                height=height,
                width=width,
                classes=_classes_from_json(meta[KEY_CLASSES]),
                modalities=modalities,
                normalisation=Normalisation.from_json(meta[KEY_NORMALISATION]),
                crop=None if crop_cols is None else _crop(crop_cols),
                untrained=meta[KEY_UNTRAINED] == "true",
                checkpoint_sha256=meta.get(KEY_CHECKPOINT_SHA256),
                exporter=meta.get(KEY_EXPORTER),
                opset=int(meta[KEY_OPSET]) if KEY_OPSET in meta else None,
                precision=meta.get(KEY_PRECISION, "fp32"),
                architecture=json.loads(meta[KEY_ARCHITECTURE]) if KEY_ARCHITECTURE in meta else None,
                refused_engines=tuple(str(e) for e in json.loads(meta.get(KEY_REFUSED_ENGINES, "[]"))),
                evidence=json.loads(meta[KEY_EVIDENCE]) if KEY_EVIDENCE in meta else None,
                confidence_fit=ConfidenceFit.from_json(meta[KEY_CONFIDENCE_FIT]) if KEY_CONFIDENCE_FIT in meta else None,
            )
            if meta[KEY_UNTRAINED] not in ("true", "false"):
                raise ValueError(f"{KEY_UNTRAINED} must be 'true' or 'false', got {quoted(meta[KEY_UNTRAINED])}")
        except (ValueError, KeyError, TypeError, IndexError, OverflowError, RecursionError, AttributeError) as exc:
            raise ModelError(one_line(f"malformed OmniUnet metadata: {type(exc).__name__}: {exc}")) from None
        info.validate()
        return info

    def validate(self) -> None:
        """Values the runtime relies on, beyond their types.

        Raises:
            ModelError: an impossible size, class table, normalisation or modality list.
        """
        if not (1 <= self.height <= 16384 and 1 <= self.width <= 16384):
            raise ModelError(f"metadata input size must be 1..16384 pixels a side, got {quoted(self.height)}x{quoted(self.width)}")
        if not 1 <= self.n_classes <= 256:
            raise ModelError(f"metadata must list 1..256 classes (labels are uint8), got {self.n_classes}")
        for i, c in enumerate(self.classes):
            if c.index != i:
                raise ModelError(f"metadata class indices must be 0..{self.n_classes - 1} in order, got {quoted(c.index)} at {i}")
            if len(c.color) != 3 or not all(0 <= v <= 255 for v in c.color):
                raise ModelError(f"metadata class {i} colour must be 3 values 0..255, got {quoted(c.color)}")
            if c.cost is not None and (isinstance(c.cost, bool) or not isinstance(c.cost, (int, float))
                                       or not math.isfinite(c.cost)):
                raise ModelError(f"metadata class {i} cost must be a finite number or null, got {quoted(c.cost)}")
        n = self.normalisation
        for name, (lo, hi) in (("depth", n.depth_clamp), ("thermal", n.thermal_clamp)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ModelError(f"metadata {name} clamp must be finite with low < high, got {(lo, hi)}")
        if not (math.isfinite(n.rgb_scale) and n.rgb_scale > 0):
            raise ModelError(f"metadata rgb_scale must be a positive number, got {n.rgb_scale}")
        unknown = [m for m in self.modalities if m not in MODALITIES]
        if unknown or "rgb" not in self.modalities or len(set(self.modalities)) != len(self.modalities):
            raise ModelError(f"metadata {KEY_MODALITIES} must include 'rgb' and be among {MODALITIES}, got {quoted(list(self.modalities))}")
        if self.crop is not None and not (0 <= self.crop[0] < self.crop[1] and self.crop[1] - self.crop[0] == self.width):
            raise ModelError(f"metadata registration crop {quoted(list(self.crop))} does not keep {self.width} columns"
                             f" (the model's input width)")
        if self.precision not in PRECISIONS:
            raise ModelError(f"metadata {KEY_PRECISION} must be one of {PRECISIONS}, got {quoted(self.precision)}")
        unknown = [e for e in self.refused_engines if e not in ENGINES]
        if unknown:
            raise ModelError(f"metadata {KEY_REFUSED_ENGINES} names unknown engines {quoted(unknown)}; known: {list(ENGINES)}")
        if self.evidence is not None:
            _check_evidence(self.evidence)
        if self.confidence_fit is not None:
            self.confidence_fit.validate(self.n_classes)


def _check_evidence(ev: object) -> None:
    """``omniunet.evidence``: exactly :data:`EVIDENCE_FIELDS`, a plain file name (no folder),
    a hex sha256, 1..:data:`EVIDENCE_MAX_FRAMES` frames and a one-line source.

    Raises:
        ModelError: naming the field.
    """
    if not isinstance(ev, Mapping) or sorted(ev) != sorted(EVIDENCE_FIELDS):
        raise ModelError(f"metadata {KEY_EVIDENCE} must be an object with exactly {', '.join(EVIDENCE_FIELDS)},"
                         f" got {quoted(ev)}")
    name = ev["file"]
    if (not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name
            or "\0" in name or len(name) > 255):
        raise ModelError(f"metadata {KEY_EVIDENCE} file must be a file name in the model's folder, got {quoted(name)}")
    sha = ev["sha256"]
    if not isinstance(sha, str) or len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise ModelError(f"metadata {KEY_EVIDENCE} sha256 must be 64 lowercase hex digits, got {quoted(sha)}")
    n = ev["frames"]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= EVIDENCE_MAX_FRAMES:
        raise ModelError(f"metadata {KEY_EVIDENCE} frames must be an integer 1..{EVIDENCE_MAX_FRAMES}, got {quoted(n)}")
    src = ev["source"]
    if not isinstance(src, str) or "\n" in src or len(src) > 1000:
        raise ModelError(f"metadata {KEY_EVIDENCE} source must be one line of text, got {quoted(src)}")

