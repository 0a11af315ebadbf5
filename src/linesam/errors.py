"""Exceptions that the command line turns into one-line messages."""


class LinesamError(Exception):
    """Base class of every error meant for a user (bad input, bad configuration)."""


class ConfigError(LinesamError):
    """A configuration file or value is malformed; the message names the key."""


class InputError(LinesamError):
    """A data file or a data value is malformed; the message names the file, line and field."""


class EstimationError(LinesamError):
    """An estimator met a numerical failure it will not hide (e.g. a singular covariance)."""
