"""Errors raised on bad input, shared across the package."""


class ConfigError(ValueError):
    """A configuration value is out of its allowed range; the message names the key."""


def require(condition: bool, key: str, allowed: str, value) -> None:
    """Raise a ConfigError naming ``key`` and what is allowed unless ``condition`` holds."""
    if not condition:
        raise ConfigError(f"{key}={value!r} is not allowed: {allowed}")


class FileFormatError(ValueError):
    """A file given to aerorl (policy, checkpoint, buffer, cache) is refused; the message names the file."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")
