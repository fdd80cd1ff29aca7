"""Frames recorded into an export: the evidence reduced precisions and other engines are
judged on at load.

``omniunet-export --evidence-frames DIR`` (and ``--int8-frames DIR``, which records the same
way) writes ``<model stem>.evidence.npz`` beside the model and names it in the model's
metadata (``omniunet.evidence``, :attr:`~omniunet_edge.contract.ModelInfo.evidence`: the file,
its sha256, the frame count and their source). The file holds up to
:data:`~omniunet_edge.contract.EVIDENCE_MAX_FRAMES` network inputs of the user's frames
(``image`` (n, 5, H, W) float16: half the bytes, and every figure below is computed on the
rounded inputs), their modality weights (``modalities`` (n, 3) float32) and the verified FP32
graph's labels on ONNX Runtime's CPU provider (``labels`` (n, H, W) uint8).

At load, ``device="auto"`` (:mod:`.backends.choice`) and the OpenVINO backend run a candidate
(bf16, f16, OpenVINO's INT8 kernels) on those frames and compare its labels with the FP32
labels (:func:`judge`): bf16 and f16 need the FP16 export's figure, an INT8 graph the
contract's INT8 figure, f32 the parity rule's label share, as the export's own gates do. A
file that is missing, of another sha256, malformed, or whose frames carry no information
(identical frames, a sensor the model reads that never varies) is no evidence: :func:`load`
returns None with the reason, and the caller stays at f32 and says why. It never raises on
a bad file: the model itself is still good.
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from . import contract
from .contract import ModelInfo
from .errors import one_line
from .files import FileRefused, read_regular, write_atomic

#: The recorded file's name: the model's stem and this suffix.
SUFFIX = ".evidence.npz"
#: The arrays the file holds, exactly.
ARRAYS = ("image", "modalities", "labels")
#: A recorded file is at most this big (four frames at 720x900 are about 27 MB uncompressed).
MAX_BYTES = 256 * 1024 * 1024
#: The image dtype on disk.
IMAGE_DTYPE = np.float16


def file_name(model: Path) -> str:
    """The recorded file's name for a model written at ``model``."""
    return Path(model).stem + SUFFIX


@dataclass(frozen=True)
class Recorded:
    """The recorded frames of one model (as :func:`load` checked them)."""

    path: Path
    images: NDArray[np.float16]  # (n, 5, H, W)
    modalities: NDArray[np.float32]  # (n, 3)
    labels: NDArray[np.uint8]  # (n, H, W): the FP32 graph's, ONNX Runtime CPU
    source: str

    def __len__(self) -> int:
        return len(self.labels)

    def frame(self, i: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(image (1, 5, H, W) float32, modalities (3,)) of frame ``i``: a network input."""
        return self.images[i : i + 1].astype(np.float32), self.modalities[i].astype(np.float32)

    def describe(self) -> str:
        return f"{len(self)} frames recorded by the export ({self.source}) in {self.path.name}"


def encode(model_out: Path, frames: Sequence[tuple[NDArray, NDArray]], label_of, source: str) -> tuple[bytes, dict]:
    """The recorded file for a model to be written at ``model_out`` (its bytes, to be written
    beside it as :func:`file_name` says once the model is in place) and the ``omniunet.evidence``
    metadata value naming it. The images are rounded to float16 and ``label_of(image,
    modalities)`` (the FP32 graph's labels) is computed on the rounded ones. At most
    :data:`~omniunet_edge.contract.EVIDENCE_MAX_FRAMES` frames are kept (the first ones)."""
    kept = list(frames)[: contract.EVIDENCE_MAX_FRAMES]
    images = np.concatenate([np.asarray(img, np.float32) for img, _ in kept]).astype(IMAGE_DTYPE)
    mods = np.stack([np.asarray(m, np.float32).reshape(3) for _, m in kept])
    labels = np.stack([np.asarray(label_of(images[i : i + 1].astype(np.float32), mods[i])).reshape(images.shape[2:])
                       for i in range(len(kept))]).astype(np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, image=images, modalities=mods, labels=labels)
    data = buf.getvalue()
    return data, {"file": file_name(model_out), "sha256": hashlib.sha256(data).hexdigest(), "frames": len(kept),
                  "source": one_line(source)[:1000]}


def write(model_out: Path, data: bytes) -> Path:
    """Write :func:`encode`'s bytes beside the model at ``model_out`` (atomically)."""
    path = Path(model_out).with_name(file_name(model_out))
    write_atomic(path, data)
    return path


def load(model_path: Path, info: ModelInfo) -> tuple[Recorded | None, str]:
    """The model's recorded frames, checked, and "" ; or None and why they are no evidence
    (the export recorded none, the file is missing or another, malformed, or its frames carry
    no information). Never raises on a bad file."""
    ev = info.evidence
    if ev is None:
        return None, f"the export of {Path(model_path).name} recorded no frames (export it with --evidence-frames DIR)"
    path = Path(model_path).with_name(str(ev["file"]))
    try:
        data = read_regular(path, MAX_BYTES)
    except FileRefused as exc:
        return None, f"its recorded frames {path} {exc.reason}"
    if hashlib.sha256(data).hexdigest() != ev["sha256"]:
        return None, f"its recorded frames {path} are not the ones the export wrote (sha256 differs)"
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            if sorted(z.files) != sorted(ARRAYS):
                return None, f"its recorded frames {path} hold {sorted(z.files)}, not {list(ARRAYS)}"
            images, mods, labels = z["image"], z["modalities"], z["labels"]
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        return None, one_line(f"its recorded frames {path} cannot be read: {type(exc).__name__}: {exc}")
    n, (h, w) = ev["frames"], (info.height, info.width)
    if (images.dtype != IMAGE_DTYPE or images.shape != (n, 5, h, w) or mods.dtype != np.float32
            or mods.shape != (n, 3) or labels.dtype != np.uint8 or labels.shape != (n, h, w)):
        return None, (f"its recorded frames {path} are image {images.dtype}{list(images.shape)}, modalities"
                      f" {mods.dtype}{list(mods.shape)}, labels {labels.dtype}{list(labels.shape)}; expected"
                      f" float16[{n}, 5, {h}, {w}], float32[{n}, 3], uint8[{n}, {h}, {w}]")
    if not np.isfinite(images).all() or not np.isin(mods, (0.0, 1.0)).all() or labels.max(initial=0) >= info.n_classes:
        return None, f"its recorded frames {path} hold non-finite inputs, modality weights other than 0/1 or labels of no class"
    why = _no_information(images, mods, info.modalities)
    if why:
        return None, f"its recorded frames {path} carry no information: {why}"
    return Recorded(path, images, mods, labels, str(ev["source"])), ""


def _no_information(images: NDArray, mods: NDArray, modalities: Sequence[str]) -> str:
    """Why the frames are no evidence ("" where they are): a single frame repeated, or a
    sensor the model reads switched off or constant in every frame."""
    if len(images) > 1 and all(np.array_equal(images[0], im) for im in images[1:]):
        return f"the {len(images)} frames are identical"
    for m in modalities:
        k = contract.MODALITIES.index(m)
        chans = list(contract.MODALITY_CHANNELS[m])
        used = [i for i in range(len(images)) if mods[i, k] == 1.0]
        if not used or all(float(np.ptp(images[i, chans])) == 0.0 for i in used):
            return f"{m} is {'off' if not used else 'constant'} in every frame"
    return ""


@dataclass(frozen=True)
class Judged:
    """A candidate's labels against the recorded FP32 labels: per frame, and the figure it needed."""

    per_frame: tuple[float, ...]
    need: float

    @property
    def mean(self) -> float:
        return float(np.mean(self.per_frame))

    @property
    def worst(self) -> float:
        return float(min(self.per_frame))

    @property
    def passed(self) -> bool:
        return self.mean >= self.need

    def figures(self) -> str:
        return (f"{100 * self.mean:.2f} % of labels equal to FP32's on {len(self.per_frame)} recorded frames"
                f" (worst {100 * self.worst:.2f} %; needs {100 * self.need:g} %)")

    def to_dict(self) -> dict:
        return {"per_frame": list(self.per_frame), "mean": self.mean, "need": self.need, "passed": self.passed}


def judge(backend, recorded: Recorded, need: float) -> Judged:
    """``backend``'s labels on each recorded frame against the FP32 labels there.

    Raises:
        OmniUnetError: the backend failed to run (its reason, on one line).
    """
    out = []
    for i in range(len(recorded)):
        labels, _ = backend.run(*recorded.frame(i))
        out.append(float(np.mean(np.asarray(labels).reshape(recorded.labels.shape[1:]) == recorded.labels[i])))
    return Judged(tuple(out), need)


def need_for(precision: str, qdq: bool) -> float:
    """The label share a candidate must reach against FP32 on the recorded frames: the
    contract's INT8 figure on an INT8 graph (any engine, any hint), the FP16 export's figure
    at a reduced precision (bf16, f16), the parity rule's label share at f32."""
    if qdq:
        return contract.MIN_AGREEMENT["int8"]
    return contract.MIN_AGREEMENT["fp16"] if precision != "f32" else contract.PARITY_MIN_AGREEMENT
