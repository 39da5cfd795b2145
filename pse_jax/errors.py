"""The exceptions a command line turns into one line and an exit status (``pse_jax.cli``).

Config dataclasses, env factories and the checks an algorithm makes of its env raise
``ConfigError`` with a message that names the value and says why; the CLIs raise ``UsageError``
for other bad input and ``RunFolderBusy`` for a folder another process trains in (status 2);
``TrainingFault`` (a run diverged), ``CheckpointError`` (no checkpoint can be read) and
``NoSpace`` (a full disk or a file-size limit met by a write) give status 3. Any other exception
is a fault of the code and keeps its traceback.
"""

import errno
import os
import re


class ConfigError(ValueError):
    """A configuration value that cannot work (a subclass of ``ValueError``, so callers that
    catch ``ValueError`` keep working)."""


class MissingExtra(ConfigError, ImportError):
    """A config that needs an optional package not installed; the message names the extra."""


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class RunFolderBusy(RuntimeError):
    """Another process trains in this run folder."""


class NoSpace(RuntimeError):
    """A write met a full disk, a quota or a file-size limit (``ulimit -f``): the message names
    the file, and the space the write needs where it is known."""


DISK_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)  # no space, file size limit, quota


def disk_full(e: BaseException | None) -> OSError | None:
    """The ``OSError`` of a full disk (or a file-size limit) behind ``e``, if any: Orbax wraps
    it in its own exceptions, and tensorstore reports it as a ``ValueError`` naming the
    ``os_error_code`` and the file."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in DISK_FULL:
            return e
        code = re.search(r"os_error_code=\\?'(\d+)", str(e))  # also inside a repr
        if code and int(code.group(1)) in DISK_FULL:
            path = re.search(r'Failed writing: "([^"]+)"', str(e))
            number = int(code.group(1))
            return OSError(number, os.strerror(number), path.group(1) if path else None)
        e = e.__cause__ or e.__context__
    return None


def no_space_message(full: OSError, needs: int | None = None, what: str = "the write") -> str:
    """The one line a ``NoSpace`` carries: the file, the reason, what the write needs."""
    where = f" writing {full.filename}" if full.filename else ""
    need = f"; {what} needs about {human_bytes(needs)}" if needs else ""
    return (
        f"no space left{where} ({full.strerror}){need}: free some, then resume (the last "
        "checkpoint and the metrics rows before it are kept)"
    )


def human_bytes(n: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


class CheckpointError(RuntimeError):
    """No checkpoint of a run folder can be read."""


class TrainingFault(RuntimeError):
    """A run diverged (NaN or inf in a loss, a gradient norm or the parameters): the message is
    the one line the CLIs print."""
