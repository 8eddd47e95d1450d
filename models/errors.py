"""Errors raised by the torch-side front ends.

Every class derives from :class:`lexisg_jax.errors.LexisgError`, so callers that
catch the library's one error type also catch these. Each message is one line and
says what to do: the package to install, the checkpoint file to download (with its
licence), the image size to use.
"""

from __future__ import annotations

from lexisg_jax.errors import LexisgError

__all__ = [
    "ModelSetupError",
    "MissingPackageError",
    "MissingWeightsError",
    "ChecksumMismatchError",
    "ImageSizeError",
    "BridgeError",
    "UpstreamOutputError",
]


class ModelSetupError(LexisgError):
    """A front-end model cannot be set up as asked (base class)."""


class MissingPackageError(ModelSetupError, ImportError):
    """An optional upstream package is not installed."""


class MissingWeightsError(ModelSetupError, FileNotFoundError):
    """A checkpoint file is not where it was said to be."""


class ChecksumMismatchError(ModelSetupError):
    """A checkpoint file does not match the manifest (size or SHA-256)."""


class ImageSizeError(ModelSetupError):
    """Images of a size the model does not accept."""


class BridgeError(LexisgError):
    """A torch <-> JAX transfer that cannot be done as asked."""


class UpstreamOutputError(LexisgError):
    """An upstream model returned outputs without the keys or shapes expected."""
