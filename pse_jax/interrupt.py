"""Ctrl-C on the host loop: the first one stops after the running compiled call, and work in a
background thread is waited for in short joins so that the signal is seen at once."""

from __future__ import annotations


class GracefulStop:
    """The first Ctrl-C asks the training loop to stop after the chunk it is running (so that no
    compiled call or checkpoint write is cut in half); a second one interrupts at once."""

    def __init__(self):
        import signal
        import threading

        self.requested = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        import signal

        self.requested = True
        signal.signal(signal.SIGINT, self._previous or signal.default_int_handler)

    def restore(self):
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def in_background(fn):
    """Start ``fn()`` in a daemon thread (an interrupted process does not wait for it); returns
    a function that waits for its result, or raises its exception."""
    import threading

    box = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001  handed to the waiting thread
            box["error"] = e

    thread = threading.Thread(target=target, daemon=True)
    thread.start()

    def wait():
        while thread.is_alive():
            thread.join(0.1)  # a short timeout keeps Ctrl-C responsive
        if "error" in box:
            raise box["error"]
        return box["result"]

    return wait
