"""Typed errors for bad input. Each names the file (and line) it came from.

Every parser in the project raises one of these instead of returning a silently
wrong array, so callers (and tests) can tell the failure modes apart.
"""

from __future__ import annotations


class WSPCT3DError(Exception):
    """Base class of every error this package raises on purpose."""


class DataFormatError(WSPCT3DError, ValueError):
    """A data file exists but its content is malformed.

    Attributes:
        path: the offending file.
        line: 1-based line number, or None when the error is not tied to a line.
    """

    def __init__(self, path, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # pickle (e.g. a multiprocessing worker's error) re-calls __init__ with these, not the formatted text
        return (type(self), (self.path, self.message, self.line))


class PointCloudFormatError(DataFormatError):
    """A velodyne `.bin` is truncated, empty or unreadable."""


class EmptyPointCloudError(PointCloudFormatError):
    """A velodyne `.bin` holds no (finite) points."""


class CalibrationFormatError(DataFormatError):
    """A calib file misses a key or has a wrong count of numbers."""


class LabelFormatError(DataFormatError):
    """A label or result line has the wrong field count or a non-number."""


class PlaneFormatError(DataFormatError):
    """A ground-plane file is malformed."""


class ImageFormatError(DataFormatError):
    """An image file cannot be decoded."""


class MissingDataError(WSPCT3DError, FileNotFoundError):
    """A required file or folder is absent."""


class InvalidFrameIdError(WSPCT3DError, ValueError):
    """A frame id is not a plain name (e.g. tries to escape the data root)."""


class ConfigError(WSPCT3DError, ValueError):
    """A config file has an unknown key, a mistyped value or an unknown variant."""


class CheckpointError(WSPCT3DError, ValueError):
    """A checkpoint or model file is missing, corrupt or incompatible."""
