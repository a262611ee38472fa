"""One exception base for slamcal, a subclass per kind of failure.

The CLI maps these to exit statuses (docs/interface.md, "Exit statuses"): 2 bad
usage or bad input, 3 a calibration that finished with undetermined parameters.
"""


class SlamcalError(Exception):
    """Base of every error slamcal reports as one clear line."""

    exit_status = 2


class ConfigError(SlamcalError):
    """A config file that is missing, malformed, or names what the URDF lacks."""


class SessionError(SlamcalError):
    """A session file that cannot be read, or holds too little usable data."""


class InputError(SlamcalError):
    """A single message or value that fails validation at the boundary."""


class CalibrationError(SlamcalError):
    """The calibration could not be computed at all (too few motions, no convergence)."""


class UndeterminedError(SlamcalError):
    """The calibration finished, but some parameters are not determined by the data."""

    exit_status = 3
