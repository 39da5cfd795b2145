"""The exceptions a command line turns into one line and an exit status (``pse_jax.cli``).

Config dataclasses, env factories and the checks an algorithm makes of its env raise
``ConfigError`` with a message that names the value and says why; the CLIs raise ``UsageError``
for other bad input and ``RunFolderBusy`` for a folder another process trains in (status 2);
``TrainingFault`` (a run diverged) and ``CheckpointError`` (no checkpoint can be read) give
status 3. Any other exception is a fault of the code and keeps its traceback.
"""


class ConfigError(ValueError):
    """A configuration value that cannot work (a subclass of ``ValueError``, so callers that
    catch ``ValueError`` keep working)."""


class MissingExtra(ConfigError, ImportError):
    """A config that needs an optional package not installed; the message names the extra."""


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class RunFolderBusy(RuntimeError):
    """Another process trains in this run folder."""


class CheckpointError(RuntimeError):
    """No checkpoint of a run folder can be read."""


class TrainingFault(RuntimeError):
    """A run diverged (NaN or inf in a loss, a gradient norm or the parameters): the message is
    the one line the CLIs print."""
