"""Error types of omniunet-edge.

Every error the library raises on purpose derives from :class:`OmniUnetError`, so an
embedding process can catch one class and keep running. Messages say what was expected and
what arrived.
"""

from __future__ import annotations


class OmniUnetError(Exception):
    """Base class of every error omniunet-edge raises on purpose."""


class InputError(OmniUnetError, ValueError):
    """A frame or argument handed to the runtime is not what the model needs."""


class ModelError(OmniUnetError):
    """A model file is missing, corrupt, or not an OmniUnet export of a known contract."""


class CalibrationError(OmniUnetError, ValueError):
    """A calibration (intrinsics, extrinsics, crop) is malformed or inconsistent."""


class CheckpointError(OmniUnetError):
    """A PyTorch checkpoint cannot be turned into the published OmniUnet."""


class ExportError(OmniUnetError):
    """The ONNX export failed or its verification against PyTorch did not pass."""


class ProviderError(OmniUnetError):
    """An ONNX Runtime execution provider was requested that this build does not have."""


class ServiceError(OmniUnetError):
    """``omniunet-serve`` could not be reached or did not answer: no socket, connection
    refused, timed out, closed mid-reply, busy, stopping; or its socket is taken."""


class FleetError(OmniUnetError):
    """``omniunet-fleet``: a Ray cluster could not be started or joined, or no worker could
    be kept alive (:mod:`omniunet_edge.fleet`)."""


class FleetUnavailable(FleetError, ImportError):
    """The fleet extra (Ray) is not installed: ``import omniunet_edge.fleet`` raises this,
    one line naming ``pip install '.[fleet]'``."""


#: Characters of a file's value an error message quotes (:func:`quoted`).
QUOTE_LIMIT = 200


def quoted(value: object, limit: int = QUOTE_LIMIT) -> str:
    """``repr(value)`` for an error message, at most ``limit`` characters of it followed by
    "... (N chars)" where longer: a value read from a file (10 MB of metadata) is quoted
    through this, so a refusal stays one short line."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} chars)"


def one_line(text: str, limit: int = 500) -> str:
    """An error reason on one line (whitespace runs collapsed), at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."
