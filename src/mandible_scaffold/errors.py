"""Exceptions that carry a message a user can act on.

Every error raised on bad input names the file, the configuration key or the slice,
what was found, and what to do about it.
"""


class ScaffoldError(Exception):
    """Base class of all errors raised by mandible-scaffold."""


class InputError(ScaffoldError):
    """The input data (CT, mask, mesh file) cannot be used as given."""


class ConfigError(ScaffoldError):
    """A case or study configuration is invalid."""


class QAError(ScaffoldError):
    """A produced mesh or volume failed quality checks; the stage stops."""
