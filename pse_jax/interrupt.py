"""Ctrl-C and SIGTERM on the host loop: the first one stops after the running compiled call,
and work in a background thread is waited for in short joins so that the signal is seen at once.
SIGTERM (what a scheduler sends before it kills a job) is handled as Ctrl-C is, but raises
``Terminated`` so that the command exits with SIGTERM's status."""

from __future__ import annotations

import signal
import threading


class Terminated(KeyboardInterrupt):
    """The process was sent SIGTERM: stopped as after Ctrl-C (the last chunk kept)."""


def raise_terminated(signum, frame):
    """A SIGTERM handler for the whole command (``pse_jax.cli``): SIGTERM raises ``Terminated``
    where the default would kill the process without a word."""
    raise Terminated


class GracefulStop:
    """The first Ctrl-C or SIGTERM asks the training loop to stop after the chunk it is running
    (so that no compiled call or checkpoint write is cut in half); a second one interrupts at
    once. ``exception()`` is what the loop raises when it stops."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self.signum = None
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}

    def _handle(self, signum, frame):
        self.requested = True
        self.signum = signum
        for s in self.SIGNALS:  # a second signal of either kind interrupts at once
            signal.signal(s, signal.default_int_handler if s == signal.SIGINT else raise_terminated)

    def exception(self) -> KeyboardInterrupt:
        return Terminated() if self.signum == signal.SIGTERM else KeyboardInterrupt()

    def restore(self):
        for s, previous in self._previous.items():
            signal.signal(s, previous if previous is not None else signal.SIG_DFL)
        self._previous = {}


def in_background(fn):
    """Start ``fn()`` in a daemon thread (an interrupted process does not wait for it); returns
    a function that waits for its result, or raises its exception."""
    box = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001  handed to the waiting thread
            box["error"] = e

    thread = threading.Thread(target=target, daemon=True)
    thread.start()

    def wait(tick=None):
        """The result; ``tick(seconds waited)`` is called about once a second meanwhile."""
        import time

        start = last = time.time()
        while thread.is_alive():
            thread.join(0.1)  # a short timeout keeps Ctrl-C responsive
            if tick is not None and time.time() - last >= 1.0:
                last = time.time()
                tick(last - start)
        if "error" in box:
            raise box["error"]
        return box["result"]

    return wait
