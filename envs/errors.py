"""The package's error type, in a module of its own so every env module can import it directly."""


class EnvError(ValueError):
    """Bad env configuration; the message names the valid choices."""
