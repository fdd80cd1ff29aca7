"""``Segmenter``: raw RealSense + Optris frames -> terrain map, every stage timed.

The API the rover software embeds: a thin front over the pipeline's stages, each in its own
module:

========== ======================= ==================================================
stage      module                  what it does
========== ======================= ==================================================
check      :mod:`checks`           shapes, dtypes, invalid sensors, whole-frame faults,
                                   masks and subclasses to plain arrays, unit heuristics
stream     :mod:`health`           the checked frames over the last ten: a stuck
                                   camera, thermal drift, depth gone (flags)
register   :mod:`registration`     thermal onto the depth grid, then the rig's crop
normalise  :mod:`normalise`        the network's (1, 5, H, W) input and modality weights
infer      :mod:`backends`         ONNX Runtime or OpenVINO: resize and argmax are in
                                   the graph
result     :mod:`result`           the output checked (:func:`checks.output_fault`), then
                                   :class:`Segmentation`, timed by :mod:`timing`
========== ======================= ==================================================

Thread-safe: one instance may be called from several threads at once (ONNX Runtime
sessions are, the OpenVINO backend serialises its runs; the statistics take a lock). Every
bad frame raises :class:`~omniunet_edge.errors.InputError`, never anything that takes the
process down.

The network's output is not trusted: every result is checked (labels below the class count,
confidence finite and in [0, 1]; three numpy reductions). A frame whose output breaks that is
returned as :meth:`Segmentation.unusable` (void, confidence 0, cost ``UNKNOWN_COST``
everywhere, ``usable`` False, flag ``model_output_invalid``), never as a NaN map. A model
that does so on the built-in sample is refused at :meth:`Segmenter.warmup`. Construction
does not run the network (the published model takes about 1.2 s a frame on a 2-core CPU);
every service and node calls ``warmup()`` before its first frame, and the per-frame check
covers a Segmenter that was never warmed up.

Long because the public API's documentation is here (each entry point says what it takes
and refuses) and so is the order of the stages; the stages themselves are the modules above.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
from collections.abc import Collection
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .calibration import MARTA, Calibration
from .checks import (
    check_choice,
    check_count,
    check_deadline,
    check_flag,
    check_frame,
    check_positive_number,
    check_rgb,
    check_tensor,
    drop_invalid,
    sensor_faults,
    switched_off,
    with_missing,
)
from .errors import InputError, ModelError
from .flags import ABSENT, LATE, THERMAL_UNREGISTRABLE, flag
from .normalise import Normalised, normalise
from .providers import CUDAConfig, OpenVINOConfig, TensorRTConfig
from .registration import REALSENSE_DEPTH_SCALE, Registrar, Sampling, depth_to_metres
from .result import Segmentation
from .confidence import apply as apply_confidence, input_features
from .contract import OUTPUT_CONFIDENCE, OUTPUT_LABELS, OUTPUT_LOGITS
from .backends import Backend, open_backend
from .health import StreamHealth
from .timing import STAGES, RollingStats, StageTimer

log = logging.getLogger(__name__)

#: What each frame fetches from the graph: the logits feed the confidence fit (:mod:`confidence`).
_OUTPUTS = (OUTPUT_LABELS, OUTPUT_CONFIDENCE, OUTPUT_LOGITS)
#: Flag set on a result that missed its deadline (value: 1); the name is :mod:`flags`'.
FLAG_LATE = LATE


class Segmenter:
    """Terrain segmentation with one exported OmniUnet.

    Args:
        model_path: an ``.onnx`` written by ``omniunet-export``.
        device: ``"auto"`` (TensorRT, then CUDA, then OpenVINO, then CPU), ``"tensorrt"``,
            ``"cuda"``, ``"openvino"`` (ONNX Runtime's provider, FP32, with the
            ``onnxruntime-openvino`` wheel) or ``"cpu"``. An explicit device that this
            onnxruntime lacks, or cannot create for this model, raises. With ``backend``
            "auto" and no TensorRT or CUDA, ``"auto"`` also measures OpenVINO's own runtime
            where it is installed and takes the faster (:mod:`~omniunet_edge.backends.choice`).
        backend: the engine, ``"auto"``, ``"onnxruntime"`` or ``"openvino"`` (OpenVINO's own
            runtime, the ``openvino`` extra; ``device`` "auto" or "cpu"): see
            :mod:`omniunet_edge.backends`.
        calibration: the camera rig, for :meth:`segment`: a :class:`Calibration`, or the
            path (str or Path) of a calibration JSON, read with :meth:`Calibration.load`.
            Default: the MaRTA rig when the model's input size is its cropped size, else
            none (only :meth:`segment_registered` then works).
        sampling: thermal registration sampling, ``"floor"`` (published) or ``"bilinear"``.
        depth_scale: metres per unit of uint16 depth frames (RealSense z16: 0.001); a
            finite number > 0.
        bgr: colour frames arrive as OpenCV B, G, R (True or False).
        threads: CPU intra-op threads, an integer 1..1024; default the physical cores.
        tensorrt: TensorRT provider settings (``TensorRTConfig``).
        cuda: CUDA provider settings (``CUDAConfig``).
        openvino: OpenVINO settings (``OpenVINOConfig``): ONNX Runtime's OpenVINO provider's,
            and the OpenVINO backend's, with its precision.
        flush_denormals: the model's CPU threads flush denormal floats to zero (see
            :class:`~omniunet_edge.backends.onnxrt.OnnxRuntimeBackend`: 1.9x faster FP32 on small weights,
            labels unchanged). Off by default: ONNX Runtime sets the mode on the creating
            thread too, which an embedding process inherits. The project's CLIs, service and
            ROS node turn it on.
        stats_window: frames kept for :meth:`stats`, an integer >= 1.
        deadline_ms: default per-frame deadline; a result that takes longer is still
            returned, marked ``late`` and counted in :meth:`stats`. None: no deadline.
        stream: the frames :meth:`segment` and :meth:`segment_registered` are given are a
            stream from one rig (True or False, default True): a stuck camera, a thermal
            offset drifting, a depth stream gone to zeros are flagged (:mod:`~omniunet_edge.health`).
            False for unrelated frames; :meth:`reset_stream` starts a new stream.

        unknown_below: a pixel whose (calibrated) confidence is below this, a number in
            [0, 1], is ``unknown`` (cost ``UNKNOWN_COST``); default the model's confidence fit's
            (``omniunet-eval --fit-confidence``; :mod:`~omniunet_edge.confidence`), none without one.

    Every setting is checked here, before the model loads, so that a wrong one fails once
    with its name instead of on every frame.

    Raises:
        ModelError: ``model_path`` is not a path; the file is missing, corrupt or not an
            OmniUnet export of a known contract version, or its size or registration crop
            does not match the calibration.
        InputError: a setting of the wrong type or value (``depth_scale="0.001"``,
            ``threads=0``, ``bgr="yes"``, ``sampling=3``, ``device=None``, ...).
        CalibrationError: ``calibration`` is a path whose file cannot be read or is invalid.
        ProviderError: the requested device is unknown or not available, or cannot be created.
    """

    def __init__(
        self,
        model_path: str | Path,
        device: str = "auto",
        calibration: Calibration | None = None,
        *,
        backend: str = "auto",
        sampling: Sampling = "floor",
        depth_scale: float = REALSENSE_DEPTH_SCALE,
        bgr: bool = False,
        threads: int | None = None,
        tensorrt: TensorRTConfig | None = None,
        cuda: CUDAConfig | None = None,
        openvino: OpenVINOConfig | None = None,
        flush_denormals: bool = False,
        stats_window: int = 1000,
        deadline_ms: float | None = None,
        stream: bool = True,
        unknown_below: float | None = None,
    ) -> None:
        if not isinstance(model_path, (str, os.PathLike)):
            raise ModelError(f"model_path must be the path of an .onnx file, got {type(model_path).__name__}")
        self.deadline_ms = check_deadline(deadline_ms)
        sampling = check_choice("sampling", sampling, ("floor", "bilinear"))
        depth_scale = check_positive_number("depth_scale", depth_scale)
        bgr = check_flag("bgr", bgr)
        stats_window = check_count("stats_window", stats_window)
        if unknown_below is not None and (not isinstance(unknown_below, (int, float)) or isinstance(unknown_below, bool)
                                          or not 0.0 <= unknown_below <= 1.0):
            raise InputError(f"unknown_below must be a number in [0, 1] or None, got {unknown_below!r}")
        self.unknown_below = unknown_below
        self._health = StreamHealth() if check_flag("stream", stream) else None
        if isinstance(calibration, (str, os.PathLike)):
            calibration = Calibration.load(calibration)
        elif calibration is not None and not isinstance(calibration, Calibration):
            raise InputError(f"calibration must be a Calibration, the path of a calibration JSON or None,"
                             f" got {type(calibration).__name__}")
        self.session: Backend = open_backend(model_path, device, backend, threads=threads, tensorrt=tensorrt,
                                             cuda=cuda, openvino=openvino, flush_denormals=flush_denormals)
        self.model_path = self.session.path
        self.info = self.session.info
        self.size = self.session.size
        if self.info.untrained:
            log.warning("%s is an UNTRAINED export (random weights): its terrain maps are meaningless",
                        self.model_path.name)
        self.calibration = self._rig_for_model(calibration)
        self._registrar = Registrar(self.calibration, sampling) if self.calibration is not None else None
        self.depth_scale = depth_scale
        self.bgr = bgr
        self._stats = RollingStats(stats_window)
        self._invalid_outputs = itertools.count()  # thread-safe counter, for the log

    def _rig_for_model(self, calibration: Calibration | None) -> Calibration | None:
        """The given rig (or MaRTA where the model has its size), checked against the size
        and the registration crop the model was exported for."""
        if calibration is None and MARTA.output_size == self.size:
            calibration = MARTA
        if calibration is None:
            return None
        if calibration.output_size != self.size:
            raise ModelError(
                f"model input is {self.size[0]}x{self.size[1]} but the calibration crops frames to"
                f" {calibration.output_size[0]}x{calibration.output_size[1]}"
            )
        if self.info.crop is not None and tuple(calibration.crop) != tuple(self.info.crop):
            raise ModelError(
                f"model {self.model_path.name} was exported for the registration crop columns"
                f" {list(self.info.crop)} but the calibration crops columns {list(calibration.crop)}"
            )
        return calibration

    # -- the network ------------------------------------------------------------------

    @property
    def providers(self) -> list[str]:
        """Where the model runs, in priority order (ONNX Runtime's providers, or the OpenVINO
        backend's device)."""
        return self.session.providers

    def node_assignment(self) -> dict[str, int]:
        """Nodes each provider actually got (empty where onnxruntime cannot tell)."""
        return self.session.node_assignment()

    def warmup(self, runs: int = 1) -> float:
        """Run the built-in sample through the network ``runs`` times (this is when TensorRT
        builds or loads its engine) and check every output; returns the ms of the first run.

        The sample is :func:`sample.synthetic_scene` of this Segmenter's calibration, through
        the whole pipeline (checks, registration, normalisation); without a calibration, a
        deterministic normalised tensor. Warm-up frames are not counted in :meth:`stats`.

        Raises:
            ModelError: the model's output on the sample breaks the contract (labels >= the
                class count, NaN/inf or out-of-range confidence), or inference fails: such
                a model would give an unusable map for every frame.
        """
        runs = max(1, check_count("runs", runs, minimum=0))
        if self.calibration is not None:
            from .sample import synthetic_scene

            scene = synthetic_scene(self.calibration)
            norm = self.prepare(scene.rgb, scene.depth, scene.thermal)
            return self.session.warmup(runs, norm.image, norm.modalities, "at warm-up on the built-in synthetic sample")
        checked = check_tensor(warmup_tensor(self.size), None, self.size, self.info.modalities)
        return self.session.warmup(runs, checked.image, checked.modalities, "at warm-up on the built-in warm-up tensor")

    # -- per frame --------------------------------------------------------------------

    def segment(
        self,
        rgb: NDArray[np.uint8],
        depth: NDArray | None,
        thermal: NDArray | None,
        *,
        invalid: Collection[str] = (),
        deadline_ms: float | None = None,
    ) -> Segmentation:
        """Raw frames -> terrain map.

        Args:
            rgb: (720, 1280, 3) uint8, RGB aligned to depth (BGR if the Segmenter has bgr).
            depth: (720, 1280) float metres or uint16 (scaled by ``depth_scale``); None if
                the depth camera is missing.
            thermal: (480, 640) float Celsius; None if the thermal camera is missing.
            invalid: sensors whose frame the driver flagged invalid ("depth", "thermal").
            deadline_ms: this frame's deadline (default the Segmenter's; ``math.inf``: none).

        Each sensor frame is checked whole before registration (NaN/inf, impossible values,
        a stuck constant frame, statistics of Kelvin or millimetres) and its faults are
        flagged, as are the repairs normalisation makes. Frames are numpy arrays or subclasses
        (converted to plain arrays; any byte order); a ``numpy.ma`` masked depth or thermal
        pixel is missing, as NaN is; a masked RGB pixel is refused. The network's output is
        checked: where it breaks the contract the map is :meth:`Segmentation.unusable`.

        Raises:
            InputError: a frame of the wrong type, shape, dtype or size, or a masked RGB pixel.
            ModelError: this Segmenter has no calibration for its model size.
        """
        return self._segment(rgb, depth, thermal, invalid, deadline_ms, registered=False)

    def segment_registered(
        self,
        rgb: NDArray[np.uint8],
        depth: NDArray | None,
        thermal: NDArray | None,
        *,
        invalid: Collection[str] = (),
        deadline_ms: float | None = None,
    ) -> Segmentation:
        """Frames already registered and cropped to the model size (the labelled BASEPROD
        layout): (H, W, 3) uint8 RGB, (H, W) depth (float metres or uint16), (H, W) float
        thermal in Celsius; None for a missing sensor. Other arguments as :meth:`segment`."""
        return self._segment(rgb, depth, thermal, invalid, deadline_ms, registered=True)

    def segment_tensor(
        self, image: NDArray[np.float32], modalities: NDArray | None = None, *, deadline_ms: float | None = None
    ) -> Segmentation:
        """An already normalised (1, 5, H, W) float32 input (R, G, B, D, T in [0, 1]) -> map.
        Bypasses registration and normalisation; ``modalities`` defaults to every sensor the
        model has.

        Raises:
            InputError: not (1, 5, H, W) float32, NaN/inf or a value outside [0, 1], or
                ``modalities`` not 3 weights in [0, 1] with RGB > 0.
        """
        timer = StageTimer()
        timer.mark("register")  # nothing to register
        with self._counting_rejects():
            deadline = self._deadline(deadline_ms)
            checked = check_tensor(image, modalities, self.size, self.info.modalities)
        timer.mark("normalise")
        return self._run_network(Normalised(checked.image, checked.modalities, {}), timer, deadline)

    def prepare(
        self,
        rgb: NDArray[np.uint8],
        depth: NDArray | None,
        thermal: NDArray | None,
        *,
        invalid: Collection[str] = (),
        registered: bool = False,
    ) -> Normalised:
        """The network input :meth:`segment` builds from these raw frames (or
        :meth:`segment_registered` from registered ones), without running the network:
        ``image`` (1, 5, H, W), ``modalities`` (3,) and the flags. Same arguments and errors."""
        return self._normalise(*self._on_model_grid(rgb, depth, thermal, invalid, registered))

    def stats(self) -> dict[str, dict[str, float]]:
        """Rolling count, mean, p50, p90, p99 and max (ms) per stage over the last frames,
        and under ``"frames"`` the totals since construction: ``segmented``,
        ``with_deadline``, ``late`` and ``rejected`` (calls refused with InputError)."""
        return self._stats.summary()

    def reset_stream(self) -> None:
        """Forget the frames seen so far: the next frame starts a new stream (another bag or
        folder, a camera restarted, an unrelated frame). Nothing where ``stream`` is False."""
        if self._health is not None:
            self._health.reset()

    @property
    def frames(self) -> int:
        """Frames segmented since construction."""
        return self._stats.count

    # -- the stages, in order ---------------------------------------------------------

    def _segment(self, rgb, depth, thermal, invalid, deadline_ms, registered: bool) -> Segmentation:
        timer = StageTimer()
        with self._counting_rejects():
            deadline = self._deadline(deadline_ms)
            grid = self._on_model_grid(rgb, depth, thermal, invalid, registered, stream=True)
        timer.mark("register")
        norm = self._normalise(*grid)
        inputs = input_features(*grid[:3])
        timer.mark("normalise")
        return self._run_network(norm, timer, deadline, inputs)

    def _on_model_grid(self, rgb, depth, thermal, invalid, registered: bool, stream: bool = False):
        """Checked frames on the model grid: (rgb, depth metres, thermal, flags, sensors
        switched off). Raw frames are registered and cropped first; registered ones only
        checked. ``stream``: the checked frames are the stream's next (its flags added)."""
        if registered:
            return self._check_frames(rgb, depth, thermal, invalid, self.size, self.size, stream)
        return self._register(rgb, depth, thermal, invalid, stream)

    def _register(self, rgb, depth, thermal, invalid, stream: bool = False):
        """Check raw frames, register thermal, crop: (rgb, depth metres, thermal, flags,
        sensors switched off) on the model grid. Thermal without usable depth is switched off
        with ``thermal_unregistrable_without_depth`` (checks: one fault, one flag)."""
        if self._registrar is None:
            raise ModelError(
                f"no calibration for a {self.size[0]}x{self.size[1]} model: pass calibration= or use segment_registered"
            )
        cal = self._registrar.calibration
        rgb, depth_m, thermal, flags, off = self._check_frames(
            rgb, depth, thermal, invalid, (cal.depth.height, cal.depth.width), (cal.thermal.height, cal.thermal.width),
            stream)
        registered = None
        if thermal is not None:
            if depth_m is None:
                flags[THERMAL_UNREGISTRABLE] = 1
                off = off | {"thermal"}
            else:
                registered = self._registrar.register(thermal, depth_m)
        rgb_c = self._registrar.crop(rgb)
        depth_c = self._registrar.crop(depth_m) if depth_m is not None else None
        return rgb_c, depth_c, registered, flags, off

    def _check_frames(self, rgb, depth, thermal, invalid, dsize, tsize, stream: bool = False):
        """Check the frames against the expected sizes (RGB/depth ``dsize``, thermal
        ``tsize``); drop the ones flagged invalid and switch off those whose whole frame is
        unusable (:func:`~omniunet_edge.checks.switched_off`); plain native arrays with
        masked pixels NaN; depth to float64 metres: (rgb, depth metres, thermal, flags,
        sensors switched off). ``stream``: the checked frames, before any is switched off,
        go to the stream's health rules."""
        depth, thermal, flags = drop_invalid(depth, thermal, invalid)
        rgb = check_rgb(rgb, dsize)
        depth_m = depth_mask = thermal_mask = seen_depth = seen_thermal = None
        off: set[str] = set()
        if depth is not None:
            depth, depth_mask = check_frame("depth", depth, dsize)
        if thermal is not None:
            thermal, thermal_mask = check_frame("thermal", thermal, tsize, floats_only=True)
            thermal = seen_thermal = with_missing(thermal, thermal_mask)
            faults = sensor_faults("thermal", thermal)
            flags.update(faults)
            if switched_off("thermal", faults, thermal.size):
                thermal = None
                off.add("thermal")
        if depth is not None:
            depth_m = seen_depth = with_missing(depth_to_metres(depth, self.depth_scale), depth_mask)
            faults = sensor_faults("depth", depth_m)
            flags.update(faults)
            if switched_off("depth", faults, depth_m.size):
                depth_m = None
                off.add("depth")
        if stream and self._health is not None:
            flags.update(self._health.observe(rgb, seen_depth, seen_thermal))
        return rgb, depth_m, thermal, flags, frozenset(off)

    def _normalise(self, rgb, depth_m, thermal, flags, off=frozenset()) -> Normalised:
        norm = normalise(rgb, depth_m, thermal, model_modalities=self.info.modalities,
                         norm=self.info.normalisation, bgr=self.bgr)
        for m in off:  # it arrived: its own flag says why it is off
            norm.flags.pop(flag(ABSENT, m), None)
        norm.flags = {**flags, **norm.flags}
        return norm

    def _run_network(self, norm: Normalised, timer: StageTimer, deadline: float | None,
                     inputs: NDArray | None = None) -> Segmentation:
        out = self.session.run(norm.image, norm.modalities, outputs=_OUTPUTS)
        labels, confidence, logits = (out[k] for k in _OUTPUTS)
        timer.mark("infer")
        fault = self.session.output_fault(labels, confidence)
        if fault is None:
            result = Segmentation(labels=labels[0], confidence=confidence[0], classes=self.info.classes,
                                  modalities=norm.used, flags=norm.flags)
            apply_confidence(result, logits, self.info.confidence_fit, self.unknown_below, inputs)
        else:
            result = Segmentation.unusable(self.size, self.info.classes, norm.used, norm.flags, fault.pixels)
            n = next(self._invalid_outputs)
            if n % 100 == 0:
                log.warning("%s: the network's output breaks the contract (%s); the map is marked unusable"
                            " (%d such frames so far)", self.model_path.name, fault.reason, n + 1)
        timer.mark("postprocess")
        result.timings = timer.timings()
        if deadline is not None:
            result.deadline_ms = deadline
            if result.timings["total"] > deadline:
                result.late = True
                result.flags[LATE] = 1
        self._stats.add(result.timings, deadline=deadline is not None, late=result.late)
        return result

    def _deadline(self, deadline_ms: float | None) -> float | None:
        d = self.deadline_ms if deadline_ms is None else check_deadline(deadline_ms)
        return None if d is None or math.isinf(d) else d

    @contextmanager
    def _counting_rejects(self):
        try:
            yield
        except InputError:
            self._stats.reject()
            raise


def warmup_tensor(size: tuple[int, int]) -> NDArray[np.float32]:
    """The deterministic normalised (1, 5, H, W) input of :meth:`Segmenter.warmup` without a
    calibration: smooth gradients and a seeded texture, every value in [0, 1]."""
    h, w = size
    yy = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    xx = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :]
    texture = np.random.default_rng(0).random((h, w), dtype=np.float32)
    channels = (0.6 * yy + 0.4 * texture, 0.5 * xx + 0.5 * texture, 0.3 + 0.4 * yy * xx,
                yy * np.ones_like(xx), 0.5 * (xx + texture))
    image = np.stack([np.broadcast_to(c, (h, w)) for c in channels])[None]
    return np.ascontiguousarray(np.clip(image, 0.0, 1.0), dtype=np.float32)


__all__ = ["FLAG_LATE", "STAGES", "Segmentation", "Segmenter", "warmup_tensor"]
