"""``Segmenter``: raw RealSense + Optris frames -> terrain map, every stage timed.

The API the rover software embeds: a thin front over the pipeline's stages, each in its own
module:

========== ======================= ==================================================
stage      module                  what it does
========== ======================= ==================================================
check      :mod:`checks`           shapes, dtypes, invalid sensors, whole-frame faults
register   :mod:`registration`     thermal onto the depth grid, then the rig's crop
normalise  :mod:`normalise`        the network's (1, 5, H, W) input and modality weights
infer      :mod:`session`          ONNX Runtime: resize and argmax are in the graph
result     :mod:`result`           :class:`Segmentation`, timed by :mod:`timing`
========== ======================= ==================================================

Thread-safe: one instance may be called from several threads at once (ONNX Runtime
sessions are; the statistics take a lock). Every bad frame raises
:class:`~omniunet_edge.errors.InputError`, never anything that takes the process down.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Collection
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .calibration import MARTA, Calibration
from .checks import check_deadline, check_frame, check_rgb, check_tensor, drop_invalid, sensor_faults
from .errors import InputError, ModelError
from .flags import LATE, THERMAL_UNREGISTRABLE
from .normalise import Normalised, normalise
from .providers import CUDAConfig, TensorRTConfig
from .registration import REALSENSE_DEPTH_SCALE, Registrar, Sampling, depth_to_metres
from .result import Segmentation
from .session import ModelSession
from .timing import STAGES, RollingStats, StageTimer

log = logging.getLogger(__name__)

#: Flag set on a result that missed its deadline (value: 1); the name is :mod:`flags`'.
FLAG_LATE = LATE


class Segmenter:
    """Terrain segmentation with one exported OmniUnet.

    Args:
        model_path: an ``.onnx`` written by ``omniunet-export``.
        device: ``"auto"`` (TensorRT, then CUDA, then CPU), ``"tensorrt"``, ``"cuda"`` or
            ``"cpu"``. An explicit device that this onnxruntime lacks raises.
        calibration: the camera rig, for :meth:`segment`. Default: the MaRTA rig when the
            model's input size is its cropped size, else none (only
            :meth:`segment_registered` then works).
        sampling: thermal registration sampling, ``"floor"`` (published) or ``"bilinear"``.
        depth_scale: metres per unit of uint16 depth frames (RealSense z16: 0.001).
        bgr: colour frames arrive as OpenCV B, G, R.
        threads: CPU intra-op threads; default the physical cores.
        tensorrt, cuda: provider settings.
        stats_window: frames kept for :meth:`stats`.
        deadline_ms: default per-frame deadline; a result that takes longer is still
            returned, marked ``late`` and counted in :meth:`stats`. None: no deadline.

    Raises:
        ModelError: missing, corrupt or not an OmniUnet export of a known contract version,
            or a size or registration crop that does not match the calibration.
        ProviderError: the requested device is not available.
    """

    def __init__(
        self,
        model_path: str | Path,
        device: str = "auto",
        calibration: Calibration | None = None,
        *,
        sampling: Sampling = "floor",
        depth_scale: float = REALSENSE_DEPTH_SCALE,
        bgr: bool = False,
        threads: int | None = None,
        tensorrt: TensorRTConfig | None = None,
        cuda: CUDAConfig | None = None,
        stats_window: int = 1000,
        deadline_ms: float | None = None,
    ) -> None:
        self.deadline_ms = check_deadline(deadline_ms)
        self.session = ModelSession(model_path, device, threads=threads, tensorrt=tensorrt, cuda=cuda)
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
        """Providers registered in the session, in priority order."""
        return self.session.providers

    def node_assignment(self) -> dict[str, int]:
        """Nodes each provider actually got (empty where onnxruntime cannot tell)."""
        return self.session.node_assignment()

    def warmup(self, runs: int = 1) -> float:
        """Run blank frames through the network (this is when TensorRT builds or loads its
        engine); returns the ms of the first run."""
        return self.session.warmup(runs)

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
        a stuck constant frame) and its faults are flagged, as are the repairs normalisation
        makes.

        Raises:
            InputError: a frame of the wrong shape, dtype or size.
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
        model has."""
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

    @property
    def frames(self) -> int:
        """Frames segmented since construction."""
        return self._stats.count

    # -- the stages, in order ---------------------------------------------------------

    def _segment(self, rgb, depth, thermal, invalid, deadline_ms, registered: bool) -> Segmentation:
        timer = StageTimer()
        with self._counting_rejects():
            deadline = self._deadline(deadline_ms)
            grid = self._on_model_grid(rgb, depth, thermal, invalid, registered)
        timer.mark("register")
        norm = self._normalise(*grid)
        timer.mark("normalise")
        return self._run_network(norm, timer, deadline)

    def _on_model_grid(self, rgb, depth, thermal, invalid, registered: bool):
        """Checked frames on the model grid: (rgb, depth metres, thermal, flags). Raw frames
        are registered and cropped first; registered ones only checked."""
        if registered:
            depth_m, thermal, flags = self._check_frames(rgb, depth, thermal, invalid, self.size, self.size)
            return rgb, depth_m, thermal, flags
        return self._register(rgb, depth, thermal, invalid)

    def _register(self, rgb, depth, thermal, invalid):
        """Check raw frames, register thermal, crop: (rgb, depth metres, thermal, flags) on
        the model grid."""
        if self._registrar is None:
            raise ModelError(
                f"no calibration for a {self.size[0]}x{self.size[1]} model: pass calibration= or use segment_registered"
            )
        cal = self._registrar.calibration
        depth_m, thermal, flags = self._check_frames(
            rgb, depth, thermal, invalid, (cal.depth.height, cal.depth.width), (cal.thermal.height, cal.thermal.width)
        )
        registered = None
        if thermal is not None:
            if depth_m is None:
                flags[THERMAL_UNREGISTRABLE] = 1
            else:
                registered = self._registrar.register(thermal, depth_m)
        rgb_c = self._registrar.crop(rgb)
        depth_c = self._registrar.crop(depth_m) if depth_m is not None else None
        return rgb_c, depth_c, registered, flags

    def _check_frames(self, rgb, depth, thermal, invalid, dsize, tsize):
        """Check the frames against the expected sizes (RGB/depth ``dsize``, thermal
        ``tsize``); drop the ones flagged invalid; depth to float64 metres."""
        depth, thermal, flags = drop_invalid(depth, thermal, invalid)
        check_rgb(rgb, dsize)
        depth_m = None
        if depth is not None:
            check_frame("depth", depth, dsize)
        if thermal is not None:
            check_frame("thermal", thermal, tsize, floats_only=True)
            flags.update(sensor_faults("thermal", thermal))
        if depth is not None:
            depth_m = depth_to_metres(depth, self.depth_scale)
            flags.update(sensor_faults("depth", depth_m))
        return depth_m, thermal, flags

    def _normalise(self, rgb, depth_m, thermal, flags) -> Normalised:
        norm = normalise(rgb, depth_m, thermal, model_modalities=self.info.modalities,
                         norm=self.info.normalisation, bgr=self.bgr)
        norm.flags = {**flags, **norm.flags}
        return norm

    def _run_network(self, norm: Normalised, timer: StageTimer, deadline: float | None) -> Segmentation:
        labels, confidence = self.session.run(norm.image, norm.modalities)
        timer.mark("infer")
        result = Segmentation(
            labels=labels[0],
            confidence=confidence[0],
            classes=self.info.classes,
            modalities=norm.used,
            flags=norm.flags,
        )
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


__all__ = ["FLAG_LATE", "STAGES", "Segmentation", "Segmenter"]
