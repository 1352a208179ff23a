"""Errors raised at the public boundary of seetrek_torch."""

__all__ = [
    "SeeTrekError",
    "InputError",
    "VideoReadError",
    "DetectorError",
    "DetectorMissingError",
    "ConfigError",
    "ItemError",
    "MissingDependencyError",
]


class SeeTrekError(Exception):
    """Base class of every error this library raises on purpose."""


class InputError(SeeTrekError, ValueError):
    """An argument (tensor, intrinsics, bounds...) has the wrong type, shape or value."""


class VideoReadError(SeeTrekError):
    """A video file is missing, unreadable, corrupt or holds no frames."""


class DetectorError(SeeTrekError):
    """The detector model could not be built, loaded or run."""


class DetectorMissingError(DetectorError):
    """The default detector model has not been built yet."""


class ConfigError(SeeTrekError, ValueError):
    """A configuration value or preset file is invalid."""


class ItemError(SeeTrekError):
    """A dataset item could not be encoded; the message names the item, ``__cause__`` is the original error.

    Attributes:
        index: position of the item in the batch handed to the collator.
        name: the item's ``id``, else its video file name (``"tensor"`` for frames).

    Re-raised from a DataLoader worker it keeps only its message (PyTorch rebuilds it from the text).
    """

    def __init__(self, message: str, index: int | None = None, name: str | None = None) -> None:
        super().__init__(message)
        self.index, self.name = index, name


class MissingDependencyError(SeeTrekError, ImportError):
    """An optional dependency (transformers for ``seetrek_torch.hf``) is not installed."""
