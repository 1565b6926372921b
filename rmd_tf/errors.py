"""The project's own error types.

Every error a user can cause with bad data or bad arguments derives from
`RmdError`; those about values also derive from `ValueError` so callers that
only know the standard library can still catch them.
"""


class RmdError(Exception):
    """Base class of every error rmd_tf raises on purpose."""


class InputError(RmdError, ValueError):
    """An argument has the wrong rank, shape, dtype or value."""


class FormatError(RmdError, ValueError):
    """A file does not follow the format it claims to have; the message names the file."""
