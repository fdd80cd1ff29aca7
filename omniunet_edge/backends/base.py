"""``Backend``: the engine-independent half of running one exported model.

Polygraphy's ``BaseRunner`` split: the base class holds what every engine shares (the path
checks, the contract metadata as :class:`~omniunet_edge.contract.ModelInfo`, the signature
check against :func:`contract.io_signature`, :meth:`Backend.output_fault`,
:meth:`Backend.warmup`, and :meth:`Backend.run` with the engine's errors on one line); an
engine (:mod:`.onnxrt`, :mod:`.openvino`) implements only ``_signature()`` and
``_run_impl(feeds, outputs)`` and loads itself in its constructor.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .. import contract
from ..checks import output_fault
from ..contract import ModelInfo
from ..errors import InputError, ModelError, OmniUnetError, ProviderError, one_line
from ..onnxfile import CHECKPOINT_KINDS, foreign_format, metadata

log = logging.getLogger(__name__)

#: ``flush_denormals`` of the project's own processes, which embed nothing else: the CLIs,
#: the service, the readiness check, the benchmark's ours side and the ROS node.
OWN_PROCESS_FLUSH_DENORMALS = True
#: The production path's outputs, in the order :meth:`Backend.run` returns them.
WANTED = (contract.OUTPUT_LABELS, contract.OUTPUT_CONFIDENCE)


def checked_path(model_path: object) -> Path:
    """``model_path`` as the Path of an existing regular file.

    Raises:
        ModelError: not a path, or the file is missing or not a regular file.
    """
    if not isinstance(model_path, (str, os.PathLike)):
        raise ModelError(f"model_path must be the path of an .onnx file, got {type(model_path).__name__}")
    try:
        path = Path(model_path)
        exists, is_file = path.exists(), path.is_file()
    except (OSError, ValueError) as exc:  # a NUL byte, a name too long
        raise ModelError(one_line(f"model path {model_path!r} cannot be used: {exc}")) from None
    if not exists:
        raise ModelError(f"model file {path} does not exist")
    if not is_file:
        raise ModelError(f"model path {path} is not a regular file")
    return path


def checkpoint_hint(path: Path) -> str:
    """Where a model file is a PyTorch checkpoint (a zip or a pickle, or named like one),
    what to do with it; "" otherwise."""
    if _format(path) in CHECKPOINT_KINDS or path.suffix.lower() in (".pt", ".pth", ".ckpt"):
        return (f" ({path.name} looks like a PyTorch checkpoint, not an exported model: make one with"
                f" `omniunet-export {path} -o {path.with_suffix('.onnx').name}`)")
    return ""


def _format(path: Path) -> str | None:
    try:
        return foreign_format(path)
    except OSError:
        return None


def refuse_foreign(path: Path) -> None:
    """Refuse, in one line and before any engine parses the graph, a file of another kind (a
    PNG, a checkpoint: by its first bytes) and an ONNX file whose metadata says it is no
    OmniUnet export of this runtime's contract (a foreign model, a too-new contract): the
    engine's own refusal of such a file is its raw text (ONNX Runtime's for a model stamped
    with an opset newer than its own). Metadata that cannot be walked (a truncated or corrupt
    file) is left to the engine's load, which says what is wrong with the file.

    Raises:
        ModelError: as :meth:`ModelInfo.from_metadata`, or the file is of another kind.
    """
    kind = _format(path)
    if kind is not None:
        raise ModelError(f"model file {path} is {kind}, not an ONNX model"
                         + (checkpoint_hint(path) or ": give the .onnx file that omniunet-export wrote"))
    try:
        meta = metadata(path)
    except (OSError, ValueError):
        return
    ModelInfo.from_metadata(meta)


#: :func:`import_problem` of a package that is not there at all.
NOT_INSTALLED = "not installed"


def import_problem(package: str) -> str | None:
    """None where ``package`` (an engine's) imports here; else why not: :data:`NOT_INSTALLED`
    (no such package), or, for a broken install whose import raises anything (a RuntimeError
    from a mismatched native library, an ImportError of a part of it), that error on one line."""
    import importlib

    try:
        importlib.import_module(package)
    except ModuleNotFoundError as exc:
        if exc.name == package:
            return NOT_INSTALLED
        return one_line(f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # a broken install raises whatever its native part raises
        return one_line(f"{type(exc).__name__}: {exc}")
    return None


def check_device(device: object) -> str:
    if not isinstance(device, str):
        raise InputError(f"device must be a string ('auto', 'tensorrt', 'cuda', 'openvino' or 'cpu'), got {device!r}")
    return device


class Backend:
    """One exported OmniUnet loaded into one inference engine.

    Subclasses set ``path``, ``info`` and ``flush_denormals`` in their constructor, call
    :meth:`_check_signature` once loaded, and implement ``_signature`` and ``_run_impl``.
    """

    #: The engine's name in :data:`omniunet_edge.backends.BACKENDS`.
    name = ""
    path: Path
    info: ModelInfo
    flush_denormals: bool = False
    #: How ``device="auto"`` chose this backend (:mod:`.choice`); None where it did not.
    selection: dict | None = None

    # -- what an engine implements ---------------------------------------------------------

    def _signature(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        """Name -> (numpy dtype name, shape) of every input and output the engine loaded."""
        raise NotImplementedError

    def _run_impl(self, feeds: dict[str, NDArray], outputs: Sequence[str]) -> list[NDArray]:
        """The engine's outputs ``outputs`` for ``feeds``, in that order, in host memory."""
        raise NotImplementedError

    @property
    def providers(self) -> list[str]:
        """Where the model runs, in priority order (ONNX Runtime's provider names; the
        OpenVINO backend names its device)."""
        raise NotImplementedError

    def node_assignment(self) -> dict[str, int]:
        """Nodes each provider actually got (empty where the engine cannot tell)."""
        return {}

    # -- shared ----------------------------------------------------------------------------

    def _engine_refused(self, engine: str) -> str | None:
        """Why the graph's export refused ``engine`` (``ModelInfo.refused_engines``: an INT8
        graph runs each engine's own kernels), or None where it did not."""
        if engine not in self.info.refused_engines:
            return None
        return f"the export of {self.path.name} measured this graph on {engine} below its {self.info.precision} gate"

    def _check_engine_allowed(self, engine: str) -> None:
        """Refuse a graph whose export measured it below its gate on ``engine``.

        Raises:
            ProviderError: the metadata names ``engine``.
        """
        why = self._engine_refused(engine)
        if why:
            raise ProviderError(f"backend {self.name!r} refused: {why} (metadata {contract.KEY_REFUSED_ENGINES});"
                                " use another backend")

    def _check_signature(self) -> None:
        expected = contract.io_signature(self.info.height, self.info.width, self.info.n_classes)
        found = self._signature()
        if found != expected:
            raise ModelError(f"model signature {found} does not match contract version"
                             f" {self.info.contract_version}: {expected}")

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the model's fixed input."""
        return self.info.height, self.info.width

    def run(self, image: NDArray[np.float32], modalities: NDArray[np.float32], *,
            outputs: Sequence[str] | None = None):
        """(1, 5, H, W) image and (3,) modality weights -> (1, H, W) uint8 labels and
        (1, H, W) float32 confidence, in host memory (the device work is finished).

        With ``outputs`` (names of :data:`contract.OUTPUT_NAMES`), a dict of those outputs by
        name instead: ``run(image, modalities, outputs=["logits"])["logits"]``.

        Raises:
            OmniUnetError: the engine failed (its reason, on one line).
        """
        feeds = {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: modalities}
        names = WANTED if outputs is None else tuple(outputs)
        try:
            got = self._run_impl(feeds, names)
        except Exception as exc:  # each engine raises its own unrelated exception types
            raise OmniUnetError(one_line(f"inference failed: {type(exc).__name__}: {exc}")) from None
        if outputs is None:
            return got[0], got[1]
        return dict(zip(names, got))

    def output_fault(self, labels: NDArray, confidence: NDArray):
        """:func:`checks.output_fault` of one :meth:`run`'s outputs against this model's
        contract: (1, H, W) uint8 labels below the class count, float32 confidence finite and
        in [0, 1]. None when they hold."""
        return output_fault(labels, confidence, self.info.n_classes, (1, *self.size))

    def warmup(self, runs: int = 1, image: NDArray[np.float32] | None = None,
               modalities: NDArray[np.float32] | None = None, what: str = "on a blank input at warm-up") -> float:
        """Run ``image`` (default: blank) through the network ``runs`` times (this is when
        TensorRT builds or loads its engine) and check every output; returns the ms of the
        first run. ``what`` says, in the refusal, which input and when.

        Raises:
            ModelError: inference fails, or the output breaks the contract (labels >= the
                class count, NaN/inf or out-of-range confidence): such a model would give
                an unusable map for every frame.
        """
        if image is None:
            image = np.zeros((1, len(contract.CHANNELS), *self.size), dtype=np.float32)
        if modalities is None:
            modalities = np.ones(len(contract.MODALITIES), dtype=np.float32)
        first = 0.0
        for i in range(max(1, runs)):
            t0 = time.perf_counter()
            try:
                labels, confidence = self.run(image, modalities)
            except ModelError:
                raise
            except OmniUnetError as exc:
                raise ModelError(one_line(f"model {self.path.name} is refused: {exc} (at warm-up)")) from None
            if i == 0:
                first = (time.perf_counter() - t0) * 1e3
            fault = self.output_fault(labels, confidence)
            if fault is not None:
                raise ModelError(one_line(
                    f"model {self.path.name} is refused: {what} its output breaks the contract"
                    f" ({fault.reason}; {fault.pixels} of {labels[0].size} pixels); every frame would be unusable"))
        log.info("warm-up: first run %.0f ms on %s, output checked", first, self.providers[0])
        return first


def seeded_feeds(size: tuple[int, int], seed: int = 0) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The seeded (1, 5, H, W) frame and (3,) all-sensor weights of the parity checks."""
    rng = np.random.default_rng(seed)
    image = rng.random((1, len(contract.CHANNELS), *size), dtype=np.float32)
    return image, np.ones(len(contract.MODALITIES), dtype=np.float32)
