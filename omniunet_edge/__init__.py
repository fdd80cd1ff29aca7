"""omniunet-edge: the OmniUnet terrain-segmentation runtime for planetary rovers.

Imports numpy, OpenCV and ONNX Runtime only; never torch.
"""

from .errors import (
    CalibrationError,
    CheckpointError,
    ExportError,
    InputError,
    ModelError,
    OmniUnetError,
    ProviderError,
)

__version__ = "0.1.0"

__all__ = [
    "CalibrationError",
    "CheckpointError",
    "ExportError",
    "InputError",
    "ModelError",
    "OmniUnetError",
    "ProviderError",
    "__version__",
]
