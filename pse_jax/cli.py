"""How every command line of pse_jax ends: one wrapper maps the errors to exit statuses.

``run_command(action)`` runs a CLI's body and returns its exit status: 0 (or the integer
``action`` returns); 2 with one ``error:`` line for bad input (``UsageError``, ``ConfigError``,
``RunFolderBusy``); 3 with one line for a diverged run or unreadable checkpoints
(``TrainingFault``, ``CheckpointError``); 130 after Ctrl-C, with the command that continues the
work when ``resume_hint()`` names one. Any other exception is a fault of the code and keeps its
traceback (docs/behaviour.md lists every case).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from pse_jax.errors import (
    CheckpointError,
    ConfigError,
    RunFolderBusy,
    TrainingFault,
    UsageError,
)

BAD_INPUT, FAULT, INTERRUPTED = 2, 3, 130
EXIT_STATUS = (
    ((UsageError, ConfigError, RunFolderBusy), BAD_INPUT),
    ((TrainingFault, CheckpointError), FAULT),
)


def run_command(
    action: Callable[[], int | None], resume_hint: Callable[[], str] | None = None
) -> int:
    """The exit status of a command line doing ``action()`` (see the module docstring)."""
    try:
        status = action()
    except KeyboardInterrupt:
        hint = resume_hint() if resume_hint is not None else ""
        print(f"\ninterrupted{f': continue with  {hint}' if hint else ''}", file=sys.stderr)
        return INTERRUPTED
    except Exception as e:
        for kinds, code in EXIT_STATUS:
            if isinstance(e, kinds):
                print(f"error: {e}", file=sys.stderr)
                return code
        raise
    # a body returns None or its exit status; anything else (a path it wrote) means success
    return status if isinstance(status, int) and not isinstance(status, bool) else 0
