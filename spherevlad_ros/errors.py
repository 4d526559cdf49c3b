"""Project error types: each names what was wrong with the input, so callers can log and count it.

All are `ValueError` subclasses as well, so code written against plain `ValueError` keeps working.
"""


class SphereVladError(Exception):
    """Base class of all project errors."""


class ConfigError(SphereVladError, ValueError):
    """A parameter is unknown, of the wrong type or out of its documented range."""


class PointCloudError(SphereVladError, ValueError):
    """A point cloud (message, file or array) cannot be read as points."""


class ModelFileError(SphereVladError, ValueError):
    """A model file is corrupt, incomplete or does not match what was asked for."""


class DatabaseError(SphereVladError, ValueError):
    """A descriptor database is corrupt, truncated or was made with another model."""


class DatasetError(SphereVladError, ValueError):
    """A dataset folder, pose file or bag cannot be read."""
