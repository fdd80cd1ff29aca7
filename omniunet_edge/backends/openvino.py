"""``OpenVINOBackend``: one exported model compiled by OpenVINO's own runtime (the
``openvino`` package, the optional ``openvino`` extra, installed beside ``onnxruntime``).

Not ONNX Runtime's OpenVINO provider (``device="openvino"``, which needs the
``onnxruntime-openvino`` wheel in place of ``onnxruntime`` and runs f32 only): OpenVINO reads
the same ``.onnx`` and compiles it for its CPU (or Intel GPU) device. :func:`openvino_plan`
decides first, from the file alone (pure file work: runs without OpenVINO installed): the
contract metadata, the device, and the compile properties:

- ``INFERENCE_PRECISION_HINT=f32`` explicitly. OpenVINO's CPU default is bf16 on CPUs with
  AVX-512 BF16 or AMX, which changes labels; bf16 (or f16) runs only where asked for
  (``OpenVINOConfig(precision="bf16")``, or ``device="auto"``'s choice, :mod:`.choice`), where
  the device offers it, and only where the export recorded frames to judge it on
  (:mod:`omniunet_edge.recorded`): never on one seeded frame.
- **The gate**, before use. Where the export recorded frames: OpenVINO's labels on them
  against the FP32 graph's, at :func:`omniunet_edge.recorded.need_for`'s figure (f32: the
  parity rule's 99.9 %; bf16/f16: the FP16 export's 99.5 %; an INT8 graph, whose integer
  kernels are OpenVINO's own: the contract's INT8 99 %, the figure its export gate used). No
  ONNX Runtime session is made. Where it recorded none: f32 by the contract's parity rule
  against ONNX Runtime's CPU provider on a seeded frame (:func:`.parity.parity`; the
  reference answers first and is freed before the compile, so the two are never in memory
  together), and an INT8 graph's labels there at the reduced figure (the one check such a
  file allows); a reduced precision is refused. A backend that fails is refused
  (``device="auto"`` then keeps ONNX Runtime). An INT8 graph does not compile at bf16 on
  OpenVINO 2026.5 ("No suitable implementations", measured on the NNCF graph at 720x900): a
  typed refusal, and ``device="auto"`` asks for f32.
- **The verified compile.** A passed gate is recorded beside the blobs it ran on
  (:data:`VERIFIED` in the model's cache folder: the model's sha256, the host and engines,
  the properties, the recorded frames and each blob's size and CRC-32); a later load whose
  blobs are those loads them without running the gate again (what made the backend's load
  four times the compile of a bare OpenVINO peer). A blob that differs (garbled on disk: it
  still loads, with other logits) is dropped before the compile and the model compiled and
  checked afresh.
- ``PERFORMANCE_HINT=LATENCY`` and ``INFERENCE_NUM_THREADS`` (default the physical cores):
  one frame at a time, as the rover runs.
- ``CACHE_DIR``: OpenVINO caches the compiled model under :func:`cache.openvino_dir`, one
  folder per precision and model (``compiled-<precision>/<sha256[:16]>``): a later load skips the compile. OpenVINO 2026.5 keys its blobs
  without the precision hint: a bf16 compile that found the f32 blob of the same file loaded
  it and gave NaN logits (0.01 % of labels equal at 720x900; the gate refused it), so the
  precisions never share a folder. A model loaded from that cache that fails its signature or
  parity check (a blob whose weights were garbled on disk loads, and failed parity on every
  load), or a compile that fails with blobs there, names the cache as the suspect and is
  compiled once more from the ONNX file; that blob replaces the cached one, and only a failure
  of the fresh compile is a refusal.
- ``CPU_DENORMALS_OPTIMIZATION`` is never set, whatever ``flush_denormals`` says: OpenVINO
  2026.5 sets FTZ/DAZ on the *calling* thread with it (measured: after the compile, the
  embedding process's main thread read 1e-320 as 0, so a hostile rig file's 1e-320 focal
  length and a 1e308 translation passed the calibration's own checks). ONNX Runtime's flag
  does the same to the thread that creates a process's first flushing session; its backend
  keeps the caller's environment around that (:mod:`omniunet_edge.fpenv`).

Long because the plan, the compile, the gate and the verified compile are one engine's
load, each step guarding the next; split, each would need the others' state.
"""

from __future__ import annotations

import json
import logging
import os
import zlib
import shutil
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from numpy.typing import NDArray

from ..cache import openvino_dir
from ..checks import MAX_THREADS, check_count, check_flag, check_instance
from .. import recorded as recorded_frames
from ..contract import ModelInfo, sha256_file
from ..files import FileRefused, read_regular, write_atomic
from ..engines import read_metadata
from ..errors import ModelError, OmniUnetError, ProviderError, one_line
from ..onnxfile import is_qdq
from ..providers import OPENVINO_PRECISIONS, OpenVINOConfig, physical_cores
from .base import NOT_INSTALLED, Backend, check_device, checked_path, import_problem, refuse_foreign
from .hostkey import host_identity
from .parity import Parity, answered, parity

log = logging.getLogger(__name__)

#: OpenVINOConfig.precision -> the device's OPTIMIZATION_CAPABILITIES entry that offers it.
_CAPABILITY = {"bf16": "BF16", "f16": "FP16"}

#: The verified-compile record in a model's cache folder, and its largest size.
VERIFIED = "verified.json"
VERIFIED_MAX_BYTES = 64 * 1024


def _blob_sum(path: Path) -> str:
    """Size and CRC-32 of a cached blob: what tells a blob garbled on disk from the verified
    one (a CRC, not a digest: the cache's writer could rewrite the record as well)."""
    crc = 0
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            crc = zlib.crc32(chunk, crc)
    return f"{path.stat().st_size}:{crc:08x}"


#: What ``pip install`` gives this backend (the BACKENDS table's extras text).
OPENVINO_EXTRA = "pip install '.[openvino]' in the omniunet-edge checkout (the openvino package)"


@dataclass(frozen=True)
class OpenVINOPlan:
    """How an OpenVINO compiled model of one file is made: the device, the compile
    properties and the contract metadata (read from the file without loading the graph)."""

    model: Path
    device: str
    properties: dict[str, str]
    precision: str
    metadata: dict[str, str]

    @property
    def cache_dir(self) -> Path | None:
        d = self.properties.get("CACHE_DIR")
        return Path(d) if d else None


def openvino_plan(path: Path, cfg: OpenVINOConfig, *, threads: int | None = None,
                  flush_denormals: bool = False) -> OpenVINOPlan:
    """The :class:`OpenVINOPlan` of ``path`` (pure file work: runs without OpenVINO).

    Raises:
        ModelError: the file is not an OmniUnet export of a known contract.
        ProviderError: a device or precision OpenVINO's backend does not take.
    """
    if cfg.device_type not in ("CPU", "GPU"):
        raise ProviderError(f"OpenVINO device_type must be CPU or GPU, got {cfg.device_type!r}")
    if cfg.precision not in OPENVINO_PRECISIONS:
        raise ProviderError(f"OpenVINO precision must be one of {', '.join(OPENVINO_PRECISIONS)},"
                            f" got {cfg.precision!r}")
    metadata = read_metadata(path)
    ModelInfo.from_metadata(metadata)  # a foreign file is refused before any compile
    props = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": str(threads or physical_cores()),
             "INFERENCE_PRECISION_HINT": cfg.precision}
    if cfg.model_cache:  # one folder per precision and model: the verified compile's blobs are this model's only
        props["CACHE_DIR"] = str((cfg.cache_dir or openvino_dir()) / f"compiled-{cfg.precision}" / sha256_file(path)[:16])
    # flush_denormals is not passed on: see the module docstring (it would flip the caller's
    # own thread to FTZ/DAZ).
    return OpenVINOPlan(path, cfg.device_type, props, cfg.precision, dict(metadata))


def openvino_version() -> str | None:
    """The installed OpenVINO's version, or None where it cannot be imported (not installed,
    or a broken install whose import raises)."""
    try:
        import openvino as ov
    except Exception:  # a broken install raises whatever its native part raises
        return None
    return str(ov.__version__)


_CORE = None
_CORE_LOCK = threading.Lock()


def core():
    """The process's one ``openvino.Core``, made on first use and kept until the process
    exits: every compile goes through it (the backend, the benchmark's peers, the export's
    measurements).

    Why one: OpenVINO 2026.5's CPU plugin (one per ``Core``) gives the thread that compiles an
    alternate signal stack of its own (``sigaltstack``, sized for AMX state) and puts back the
    one it found when its ``Core`` is destroyed. Two ``Core`` objects destroyed in the order
    they were made left the main thread on the first one's unmapped stack, and the next
    signal (Ctrl-C, SIGTERM, any Python handler) killed the process with SIGSEGV (measured:
    ``si_code`` SI_KERNEL, the kernel could not write the signal frame). With one ``Core``
    the stack it sets lives as long as the process.
    """
    global _CORE
    with _CORE_LOCK:
        if _CORE is None:
            import openvino as ov

            _CORE = ov.Core()
        return _CORE


def compile_model(plan: OpenVINOPlan):
    """``(compiled model, compile seconds)`` of ``plan``: the one place OpenVINO compiles
    an OmniUnet (the backend and the benchmark's OpenVINO peers), on :func:`core`.

    Raises:
        ProviderError: the device lacks the precision asked for.
        ModelError: OpenVINO cannot read or compile the file (its reason, on one line).
    """
    try:
        core_ = core()
    except Exception as exc:  # OpenVINO's own exception types: a plugin that cannot load
        raise ProviderError(one_line(f"OpenVINO cannot start here: {type(exc).__name__}: {exc}")) from None
    try:
        caps = [str(c) for c in core_.get_property(plan.device, "OPTIMIZATION_CAPABILITIES")]
    except Exception as exc:  # OpenVINO raises RuntimeError for a device it lacks
        raise ProviderError(one_line(f"OpenVINO has no {plan.device} device here: {exc}")) from None
    if plan.precision != "f32" and _CAPABILITY[plan.precision] not in caps:
        raise ProviderError(f"OpenVINO precision {plan.precision} refused: the {plan.device} device here does"
                            f" not offer it (it offers {', '.join(caps)})")
    t0 = time.perf_counter()
    try:
        compiled = core_.compile_model(str(plan.model), plan.device, plan.properties)
    except Exception as exc:  # OpenVINO's own exception types
        raise ModelError(one_line(f"OpenVINO cannot compile model {plan.model}: {type(exc).__name__}: {exc}")) from None
    return compiled, time.perf_counter() - t0


def loaded_from_cache(compiled) -> bool:
    """Whether OpenVINO loaded ``compiled`` from its compiled-model cache (False where the
    device cannot tell)."""
    try:
        return bool(compiled.get_property("LOADED_FROM_CACHE"))
    except Exception:  # OpenVINO raises RuntimeError for a property a device lacks
        return False


def element_type_name(t) -> str:
    """OpenVINO's element type as its short name: "f32", "bf16"."""
    return getattr(t, "type_name", None) or getattr(t, "get_type_name", lambda: str(t))()


class OpenVINOBackend(Backend):
    """One exported OmniUnet compiled by OpenVINO (``backend="openvino"``).

    Args:
        model_path: an ``.onnx`` written by ``omniunet-export``.
        device: ``"auto"`` or ``"cpu"`` (OpenVINO's ``OpenVINOConfig.device_type``, CPU by
            default); another device is ONNX Runtime's.
        threads: OpenVINO's inference threads; default the physical cores.
        openvino: device, precision and compiled-model cache (:class:`OpenVINOConfig`).
        flush_denormals: accepted as the other backends do, never passed to OpenVINO (it would set
            FTZ/DAZ on the calling thread: the module docstring).
        reference: the ONNX Runtime CPU backend the parity run compares with; default a new
            one on the same file without denormal flushing (which would set FTZ/DAZ on the
            caller's thread), dropped after the check.

    Runs are serialised (one infer request; OpenVINO's requests are not thread-safe).

    Raises:
        ModelError: the file is missing, corrupt or not an OmniUnet export.
        InputError: a setting of the wrong type or value.
        ProviderError: OpenVINO is not installed, the device lacks the precision, or the
            compiled model fails its gate against ONNX Runtime's CPU provider.
    """

    name = "openvino"

    def __init__(self, model_path: str | Path, device: str = "auto", *, threads: int | None = None,
                 openvino: OpenVINOConfig | None = None, flush_denormals: bool = False,
                 reference: Backend | None = None, recorded: recorded_frames.Recorded | None = None) -> None:
        device = check_device(device)
        threads = check_count("threads", threads, maximum=MAX_THREADS, optional=True)
        check_instance("openvino", openvino, OpenVINOConfig)
        self.flush_denormals = check_flag("flush_denormals", flush_denormals)
        self.path = checked_path(model_path)
        refuse_foreign(self.path)
        if device not in ("auto", "cpu"):
            raise ProviderError(f"backend 'openvino' runs on OpenVINO's own device (OpenVINOConfig.device_type);"
                                f" device must be 'auto' or 'cpu', got {device!r}")
        problem = import_problem("openvino")
        if problem == NOT_INSTALLED:
            raise ProviderError(f"backend 'openvino' needs OpenVINO, which is not installed ({OPENVINO_EXTRA})")
        if problem is not None:
            raise ProviderError(f"backend 'openvino' needs OpenVINO, which is installed but cannot be imported here:"
                                f" {problem} (reinstall it: {OPENVINO_EXTRA})")
        self.plan = openvino_plan(self.path, openvino or OpenVINOConfig(), threads=threads,
                                  flush_denormals=self.flush_denormals)
        self.info = ModelInfo.from_metadata(self.plan.metadata)
        self._check_engine_allowed("openvino")  # before the compile
        self.qdq = is_qdq(self.path)
        #: The frames the export recorded (the gate's evidence), or None and why not.
        self.recorded, self.recorded_why = ((recorded, "") if recorded is not None
                                            else recorded_frames.load(self.path, self.info))
        if self.plan.precision != "f32" and not self.qdq and self.recorded is None:
            raise ProviderError(f"backend 'openvino' ({self.plan.precision}) refused: a reduced precision is judged"
                                f" on frames that carry information, never on one seeded frame, and"
                                f" {self.recorded_why}; use precision='f32'")
        self._lock = threading.Lock()
        #: The gate's figures against ONNX Runtime's CPU provider.
        self.parity: Parity = self._compile_checked(reference)

    def _compile_checked(self, reference: Backend | None) -> Parity:
        """:meth:`_compile` the plan; where that fails on a model OpenVINO loaded from its
        compiled-model cache (a blob whose weights were garbled on disk loads, and then fails
        the parity check on every load), or the compile fails with blobs in the cache, the
        cache is the suspect: the model is compiled once more from the ONNX file, into an
        empty folder beside the cache, and that blob replaces the cached one. Only a failure
        of that fresh compile is the model's own (raised as it is).

        Raises:
            ModelError, ProviderError: as :meth:`_compile`, from the fresh compile.
        """
        cache = self.plan.cache_dir
        try:
            return self._compile(self.plan, reference)
        except (ModelError, ProviderError) as exc:
            if cache is None or not (self._from_cache or (self._from_cache is None and isinstance(exc, ModelError)
                                                          and any(cache.glob("*.blob")))):
                raise
            log.warning("OpenVINO's compiled-model cache %s is the suspect: %s %s failed (%s); dropping the"
                        " cached blob and compiling %s again from the ONNX file, once", cache,
                        "the cached compile of" if self._from_cache else "with blobs there, the compile of",
                        self.path.name, exc, self.path.name)
        self._compiled = self._request = None  # the suspect blob's model, before its file is replaced
        try:
            fresh = Path(tempfile.mkdtemp(prefix=".fresh-", dir=cache))
        except OSError as exc:
            log.warning("cannot make a folder in OpenVINO's cache %s (%s): compiling %s without the cache", cache,
                        exc.strerror or exc, self.path.name)
            return self._compile(replace(self.plan, properties={
                k: v for k, v in self.plan.properties.items() if k != "CACHE_DIR"}), reference)
        try:
            return self._compile(replace(self.plan, properties={**self.plan.properties, "CACHE_DIR": str(fresh)}),
                                 reference)
        finally:
            for blob in fresh.glob("*.blob"):  # a correct compile of the file, passed or not
                try:
                    os.replace(blob, cache / blob.name)
                    log.warning("replaced the cached OpenVINO blob %s with a fresh compile of %s", cache / blob.name,
                                self.path.name)
                except OSError as exc:
                    log.warning("cannot replace the cached OpenVINO blob %s: %s", cache / blob.name, exc.strerror or exc)
            shutil.rmtree(fresh, ignore_errors=True)

    def _compile(self, plan: OpenVINOPlan, reference: Backend | None) -> Parity:
        """Compile (or load from OpenVINO's cache) ``plan``, check the signature and the
        gate; ``_from_cache`` says whether the model came from the cache (None where the
        compile itself failed). A compile loaded from the blobs a passed gate verified
        (:meth:`_verified`) is not checked again; the seeded reference, where the gate needs
        one, answers before the compile and is freed (:func:`.parity.answered`)."""
        self._from_cache = None
        verified = self._verified(plan)
        answers = None if verified is not None or self.recorded is not None else self._answers(reference)
        self._compiled, self.compile_s = compile_model(plan)
        self._from_cache = loaded_from_cache(self._compiled)
        self._check_signature()
        self._request = self._compiled.create_infer_request()
        self._ports = {p.get_any_name(): p for p in self._compiled.outputs}
        #: What OpenVINO compiled to ("f32", "bf16"): the hint asked for, as the device took it.
        self.precision = element_type_name(self._compiled.get_property("INFERENCE_PRECISION_HINT"))
        log.info("OpenVINO %s %s %s in %.1f s (%s, %s threads)", plan.device,
                 "loaded the cached compile of" if self._from_cache else "compiled", self.path.name,
                 self.compile_s, self.precision, plan.properties["INFERENCE_NUM_THREADS"])
        if verified is not None and self._from_cache:
            log.info("OpenVINO %s: the compile its gate verified (%s), loaded from %s", self.path.name,
                     verified.figures(), plan.cache_dir)
            return verified
        if answers is None and self.recorded is None:  # the verified blobs were not there after all
            answers = self._answers(reference)
        result = self._check_parity(answers)
        self._write_verified(plan, result)
        return result

    def _answers(self, reference: Backend | None) -> list[dict]:
        """The seeded reference's outputs (:func:`.parity.answered`): ``reference``'s, or those
        of an ONNX Runtime CPU session of the file made for it and freed at once."""
        from .onnxrt import OnnxRuntimeBackend

        try:
            # Its own reference never flushes denormals: OpenVINO does not either, and ONNX
            # Runtime's flag sets FTZ/DAZ on the thread that creates the session (the caller's).
            ref = reference or OnnxRuntimeBackend(self.path, "cpu", threads=int(self.plan.properties[
                "INFERENCE_NUM_THREADS"]), flush_denormals=False)
            return answered(ref)
        except (OmniUnetError, OSError, ValueError) as exc:
            raise ModelError(one_line(f"model {self.path.name}: the OpenVINO parity run failed: {exc}")) from None

    def _check_parity(self, answers: list[dict] | None) -> Parity:
        """The gate: on the frames the export recorded, labels against the FP32 graph's
        (:func:`omniunet_edge.recorded.judge`, at :func:`~omniunet_edge.recorded.need_for`'s
        figure); where it recorded none, the seeded frame against ONNX Runtime CPU's
        ``answers`` (:func:`.parity.parity`: f32 by the contract's parity rule; an INT8
        graph's labels at the reduced figure, the only check such a file allows)."""
        try:
            if self.recorded is not None:
                result = Parity.recorded(recorded_frames.judge(
                    self, self.recorded, recorded_frames.need_for(self.plan.precision, self.qdq)))
            else:
                result = parity(self, answers, reduced=self.plan.precision != "f32" or self.qdq)
        except (OmniUnetError, OSError, ValueError) as exc:
            raise ModelError(one_line(f"model {self.path.name}: the OpenVINO parity run failed: {exc}")) from None
        if not result.passed:
            against = ("the FP32 graph's on the frames its export recorded" if result.gate == "recorded"
                       else "ONNX Runtime CPU's on a seeded frame")
            raise ProviderError(f"backend 'openvino' ({self.plan.precision}) refused: OpenVINO's results on"
                                f" {self.path.name} differ from {against}"
                                f" ({result.figures()}; it needs {result.rule()}); use backend='onnxruntime'")
        log.info("OpenVINO (%s%s) agrees with %s on %s: %s", self.precision,
                 ", INT8 graph: labels gated" if self.qdq else "",
                 "FP32 on the recorded frames" if result.gate == "recorded" else "ONNX Runtime CPU",
                 self.path.name, result.figures())
        return result

    # -- the verified compile ------------------------------------------------------------------

    def _verified_key(self, plan: OpenVINOPlan) -> dict:
        """What a verified compile depends on: the model, the host and engines, the compile
        properties and the recorded frames the gate ran on."""
        ev = self.info.evidence
        return {"sha256": sha256_file(self.path),
                "host": host_identity(int(plan.properties["INFERENCE_NUM_THREADS"]), plan.precision,
                                      openvino=openvino_version()),
                "properties": {k: v for k, v in plan.properties.items() if k != "CACHE_DIR"},
                "recorded": None if ev is None or self.recorded is None else ev["sha256"]}

    def _verified(self, plan: OpenVINOPlan) -> Parity | None:
        """The gate a compile in ``plan``'s cache folder passed, where its record
        (:data:`VERIFIED`) is this model's, host's and settings', and every blob there is the
        one it verified (size and CRC-32); else None. Blobs that differ from the verified
        ones (garbled on disk) are dropped, with a warning, so the compile starts afresh."""
        cache = plan.cache_dir
        if cache is None:
            return None
        path = cache / VERIFIED
        try:
            rec = json.loads(read_regular(path, VERIFIED_MAX_BYTES))
            blobs = rec["blobs"]
            gate = Parity.from_dict(rec["gate"])
            if {k: rec.get(k) for k in ("sha256", "host", "properties", "recorded")} != self._verified_key(plan):
                return None
            if not isinstance(blobs, dict) or not blobs:
                return None
        except FileRefused:
            return None
        except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as exc:
            log.warning("ignoring OpenVINO's verified-compile record %s: %s", path, one_line(f"{type(exc).__name__}: {exc}"))
            return None
        found = {b.name: b for b in cache.glob("*.blob")}
        bad = sorted(n for n in set(found) | set(blobs) if n not in found or n not in blobs
                     or _blob_sum(found[n]) != blobs[n])
        if not bad:
            return gate
        log.warning("OpenVINO's compiled-model cache %s is not what the gate verified (%s differs): dropping its"
                    " blobs and compiling %s again from the ONNX file", cache, ", ".join(bad), self.path.name)
        for b in [*found.values(), path]:
            try:
                b.unlink()
            except OSError as exc:
                log.warning("cannot remove %s: %s", b, exc.strerror or exc)
        return None

    def _write_verified(self, plan: OpenVINOPlan, gate: Parity) -> None:
        """Record that the blobs now in ``plan``'s cache folder passed ``gate`` (a later load
        of them skips it); a cache that cannot be written costs the gate next time, nothing else."""
        cache = plan.cache_dir
        if cache is None or cache != self.plan.cache_dir:  # a fresh compile's own folder: moved after
            return
        blobs = {b.name: _blob_sum(b) for b in cache.glob("*.blob")}
        if not blobs:
            return
        try:
            write_atomic(cache / VERIFIED, json.dumps({**self._verified_key(plan), "gate": gate.to_dict(),
                                                       "blobs": blobs}, indent=1) + "\n")
        except (OSError, FileRefused) as exc:
            log.warning("cannot record OpenVINO's verified compile in %s: %s", cache, getattr(exc, "reason", exc))

    def _signature(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        out = {}
        for port in [*self._compiled.inputs, *self._compiled.outputs]:
            shape = port.get_partial_shape()
            dims = tuple(int(d) for d in shape.to_shape()) if shape.is_static else (str(shape),)
            out[port.get_any_name()] = (str(port.get_element_type().to_dtype()), dims)
        return out

    @property
    def providers(self) -> list[str]:
        return [f"OpenVINO:{self.plan.device}"]

    def free(self) -> None:
        """Drop the compiled model now (a candidate ``device="auto"`` measured and did not take)."""
        with self._lock:
            self._compiled = self._request = None

    def _run_impl(self, feeds: dict[str, NDArray], outputs: Sequence[str]) -> list[NDArray]:
        ports = [self._ports[name] for name in outputs]
        with self._lock:
            result = self._request.infer(feeds)  # copies the outputs (share_outputs=False)
            return [result[p] for p in ports]
