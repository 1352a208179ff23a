"""Errors raised at the public boundary of seetrek_torch."""

__all__ = [
    "SeeTrekError",
    "InputError",
    "VideoReadError",
    "DetectorError",
    "DetectorMissingError",
    "ConfigError",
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
