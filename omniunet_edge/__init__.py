"""omniunet-edge: the OmniUnet terrain-segmentation runtime for planetary rovers.

Imports numpy, OpenCV and ONNX Runtime only; never torch. The public API::

    from omniunet_edge import Segmenter, Calibration
    seg = Segmenter("omniunet.onnx", device="auto", calibration=Calibration.load("rig.json"))
    result = seg.segment(rgb, depth, thermal)   # a Segmentation

Layout: the core pipeline is one module per stage (``checks``, ``registration``,
``normalise``, ``session``, ``result``; ``segmenter`` is the front over them) beside the
knowledge they share (``contract``, ``calibration``, ``flags``, ``providers``, ``cache``,
``errors``). The optional wings are folders: ``eval/`` (metrics, reports, figures),
``serve/`` (the socket service), ``ros/`` (ROS 2 messages) and ``cli/``.
"""

from .calibration import MARTA, Calibration, Intrinsics
from .contract import TerrainClass
from .errors import (
    CalibrationError,
    CheckpointError,
    ExportError,
    InputError,
    ModelError,
    OmniUnetError,
    ProviderError,
)
from .result import Segmentation
from .segmenter import Segmenter

__version__ = "0.1.0"

__all__ = [
    "MARTA",
    "Calibration",
    "CalibrationError",
    "CheckpointError",
    "ExportError",
    "InputError",
    "Intrinsics",
    "ModelError",
    "OmniUnetError",
    "ProviderError",
    "Segmentation",
    "Segmenter",
    "TerrainClass",
    "__version__",
]
