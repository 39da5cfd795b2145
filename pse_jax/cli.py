"""How every command line of pse_jax ends: one wrapper maps the errors to exit statuses.

``run_command(action)`` runs a CLI's body and returns its exit status: 0 (or the integer
``action`` returns); 2 with one ``error:`` line for bad input (``UsageError``, ``ConfigError``,
``RunFolderBusy``); 3 with one line for a diverged run or unreadable checkpoints
(``TrainingFault``, ``CheckpointError``), for a full disk (``NoSpace``) and for a lost peer of a
multi-process job (``PeerLost``); 130 after Ctrl-C and 143 after SIGTERM (what a scheduler
sends; training keeps its last chunk either way), with the command that continues the work when
``resume_hint()`` names one. Any other exception is a fault of the code and keeps its traceback
(docs/behaviour.md lists every case).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable

from pse_jax.distributed import PeerLost, is_multiprocess, lost_peer
from pse_jax.errors import (
    CheckpointError,
    ConfigError,
    NoSpace,
    RunFolderBusy,
    TrainingFault,
    UsageError,
    disk_full,
    no_space_message,
)
from pse_jax.interrupt import Terminated, raise_terminated
from pse_jax.threefry_cpu import use_unrolled_threefry_on_cpu

BAD_INPUT, FAULT, INTERRUPTED, TERMINATED = 2, 3, 130, 143
EXIT_STATUS = (
    ((UsageError, ConfigError, RunFolderBusy), BAD_INPUT),
    ((TrainingFault, CheckpointError, NoSpace, PeerLost), FAULT),
)


def run_command(
    action: Callable[[], int | None], resume_hint: Callable[[], str] | None = None
) -> int:
    """The exit status of a command line doing ``action()`` (see the module docstring). One
    process of several that fails leaves at once (``_leave_job``)."""
    try:
        status = _run_command(action, resume_hint)
    except BaseException as e:
        if is_multiprocess():
            lost = lost_peer(e)  # an Orbax save or a barrier met a peer gone
            if lost is not None:
                print(f"error: {lost}", file=sys.stderr)
                _leave_job(FAULT)
            import traceback

            traceback.print_exc()
            _leave_job(1)
        raise
    if status and is_multiprocess():
        _leave_job(status)
    return status


def _leave_job(status: int) -> None:
    """Exit a multi-process job now, without JAX's shutdown barrier: the peers still running
    would hold it for minutes, then abort with a stack trace. They see this process gone at
    their next collective (``pse_jax.distributed.PeerLost``) and stop with one line too."""
    import time

    from pse_jax.distributed import is_primary

    sys.stdout.flush()
    sys.stderr.flush()
    if is_primary():  # the others first: process 0 serves the job, its end aborts them
        time.sleep(1.0)
    os._exit(status)


def _run_command(action, resume_hint) -> int:
    use_unrolled_threefry_on_cpu()  # this project's programs compile JAX's hash faster on CPU
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, raise_terminated) if in_main else None
    if in_main and hasattr(signal, "SIGXFSZ"):  # a file-size limit: an OSError, not a kill
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        status = action()
    except KeyboardInterrupt as e:
        hint = resume_hint() if resume_hint is not None else ""
        if hint and is_multiprocess():
            hint += "  on every process of the job, launched as before"
        what = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
        print(f"\n{what}{f': continue with  {hint}' if hint else ''}", file=sys.stderr)
        return TERMINATED if isinstance(e, Terminated) else INTERRUPTED
    except Exception as e:
        for kinds, code in EXIT_STATUS:
            if isinstance(e, kinds):
                print(f"error: {e}", file=sys.stderr)
                return code
        full = disk_full(e)  # a write outside the checkpoint and metrics ones (which say more)
        if full is not None:
            print(f"error: {no_space_message(full)}", file=sys.stderr)
            return FAULT
        raise
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    # a body returns None or its exit status; anything else (a path it wrote) means success
    return status if isinstance(status, int) and not isinstance(status, bool) else 0
