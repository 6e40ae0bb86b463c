"""Errors that the command line turns into one-line messages and exit codes.

Exit codes follow the usual Unix convention: 0 success, 1 runtime failure, 2 usage or input error.
"""


class HiftError(Exception):
    """Base class: a failure the user should see as one line, without a traceback."""

    exit_code = 1


class InputError(HiftError):
    """Bad user input: a missing path, a malformed box, an unreadable file (exit code 2)."""

    exit_code = 2


class CheckpointError(InputError):
    """A checkpoint that is missing, unreadable or does not fit the model (exit code 2)."""


class ConfigError(InputError):
    """A configuration file with an unknown key or a value of the wrong type (exit code 2)."""


class FrameError(HiftError):
    """A frame that cannot be decoded or has the wrong size (exit code 1, results so far kept)."""

    def __init__(self, message, index=None):
        super().__init__(message)
        self.index = index


class Cancelled(HiftError):
    """The user cancelled an interactive step (Esc in the box selection): exit 130, like Ctrl-C."""

    exit_code = 130
