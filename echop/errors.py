"""Errors caused by the user's input (arguments, files, configs). The command line turns any of them into
``echop <command>: error: <message>`` and exit code 2; everything else is a bug and keeps its traceback."""


class EchopError(Exception):
    """Base of every error whose message tells the user what to fix."""


class InputError(EchopError, ValueError):
    """A bad argument or input file."""


class ConfigError(EchopError, KeyError):
    """An unknown or mistyped config key."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""
