"""Errors that reach the user as one clear line (exit code 2), never a traceback."""


class InputError(Exception):
    """Bad input from the user: a file, a key, a value. The message names all three and what was
    expected; the CLI prints it as one line and exits 2."""


class ConfigError(InputError):
    """A config file problem (file, key, value, choices)."""


class SafetyError(Exception):
    """A command failed validation; it must not leave the process."""


class TransitionError(Exception):
    """An operator request that the supervisor's current state does not allow (reported to the
    operator, e.g. HTTP 409; changes nothing)."""


class StageTimeout(Exception):
    """A pipeline stage (source, detector, localizer, actuation, output) did not return within
    its deadline; the call is abandoned and its late result discarded."""
