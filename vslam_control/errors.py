"""The one exception type that user-facing tools turn into a one-line error and exit code 2."""


class ConfigError(ValueError):
    """A configuration value is invalid. ``param`` names it as ``section.key``."""

    def __init__(self, param: str, message: str):
        super().__init__(f'{param}: {message}')
        self.param = param
        self.message = message


def first_line(exc: BaseException) -> str:
    """An exception as one line for an error message: its text's first line, or its type when it has no text."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
