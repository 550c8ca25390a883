"""Errors a user can act on.

Library code raises :class:`AlworkError` (or a subclass) with one line that names the
file, line or key at fault; the CLI prints that line and exits non-zero, no traceback.
"""


class AlworkError(Exception):
    """A problem with the user's input, data or environment, stated in one line."""


class ConfigError(AlworkError):
    """An unknown key, a wrong type or an inconsistent value in a config."""


class DataError(AlworkError):
    """A data file that cannot be read: wrong size, malformed line, NaN coordinates."""


class PluginError(AlworkError):
    """A plug-in (backend or strategy) that cannot be found, built or used as one."""


class NoSpaceError(AlworkError):
    """The disk (or a quota) filled while writing: nothing half-written was kept."""
