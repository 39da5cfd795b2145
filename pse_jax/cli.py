"""How every command line of pse_jax ends: one wrapper maps the errors to exit statuses.

``run_command(action)`` runs a CLI's body and returns its exit status: 0 (or the integer
``action`` returns); 2 with one ``error:`` line for bad input (``UsageError``, ``ConfigError``,
``RunFolderBusy``); 3 with one line for a diverged run or unreadable checkpoints
(``TrainingFault``, ``CheckpointError``); 130 after Ctrl-C and 143 after SIGTERM (what a scheduler
sends; training keeps its last chunk either way), with the command that continues the work when
``resume_hint()`` names one. Any other exception is a fault of the code and keeps its
traceback (docs/behaviour.md lists every case).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

from pse_jax.errors import (
    CheckpointError,
    ConfigError,
    RunFolderBusy,
    TrainingFault,
    UsageError,
)
from pse_jax.interrupt import Terminated, raise_terminated

BAD_INPUT, FAULT, INTERRUPTED, TERMINATED = 2, 3, 130, 143
EXIT_STATUS = (
    ((UsageError, ConfigError, RunFolderBusy), BAD_INPUT),
    ((TrainingFault, CheckpointError), FAULT),
)


def run_command(
    action: Callable[[], int | None], resume_hint: Callable[[], str] | None = None
) -> int:
    """The exit status of a command line doing ``action()`` (see the module docstring)."""
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, raise_terminated) if in_main else None
    try:
        status = action()
    except KeyboardInterrupt as e:
        hint = resume_hint() if resume_hint is not None else ""
        what = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
        print(f"\n{what}{f': continue with  {hint}' if hint else ''}", file=sys.stderr)
        return TERMINATED if isinstance(e, Terminated) else INTERRUPTED
    except Exception as e:
        for kinds, code in EXIT_STATUS:
            if isinstance(e, kinds):
                print(f"error: {e}", file=sys.stderr)
                return code
        raise
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    # a body returns None or its exit status; anything else (a path it wrote) means success
    return status if isinstance(status, int) and not isinstance(status, bool) else 0
