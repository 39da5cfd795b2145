"""The exception a configuration that cannot work raises.

Config dataclasses, env factories and the checks an algorithm makes of its env raise
``ConfigError`` with a message that names the value and says why; the CLIs print it as one line
and exit with status 2. Any other exception is a fault of the code and keeps its traceback.
"""


class ConfigError(ValueError):
    """A configuration value that cannot work (a subclass of ``ValueError``, so callers that
    catch ``ValueError`` keep working)."""


class MissingExtra(ConfigError, ImportError):
    """A config that needs an optional package not installed; the message names the extra."""
