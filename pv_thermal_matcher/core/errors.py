"""Domain exceptions of pv_thermal_matcher.

Every error the library raises on purpose derives from :class:`PvThermalError`, so callers (the
node, the bag processor) can catch the library's failures without catching programming errors.
"""


class PvThermalError(Exception):
    """Base class of all pv_thermal_matcher errors."""


class ConfigError(PvThermalError, ValueError):
    """A configuration value is invalid; the message names the field and what is allowed."""


class InputError(PvThermalError, ValueError):
    """An input (image, fix, attitude, camera info) is malformed or unusable."""


class GeometryError(PvThermalError):
    """A geometric computation has no valid answer (a ray parallel to the ground ...)."""


class BagError(PvThermalError):
    """A bag cannot be read or written, or lacks a topic that is needed."""


class SmootherError(PvThermalError):
    """The adjustment failed in a way that could not be isolated to single factors."""
