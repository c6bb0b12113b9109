"""Ending a run cleanly on a signal: the first finishes the chunk in flight, a second aborts."""

import signal
import sys
import threading
from collections.abc import Callable


class StopOnInterrupt:
    """Every signal that asks a process to end (`SIGNALS`: Ctrl-C; SIGTERM from SLURM,
    `timeout`, `docker stop` and systemd; SIGHUP, a closed terminal; SIGQUIT, Ctrl-\\;
    SIGUSR1/SIGUSR2, which SLURM's `--signal` sends ahead of a time limit; SIGXCPU, a
    batch scheduler's CPU limit) ends the run the same clean way. The first asks the
    chunk driver to stop after the chunk in flight (called as the driver's `stop`); a
    second raises KeyboardInterrupt (the stream stops at once and its whole chunks are
    exported; one more aborts the export). `signum` is the first one (the exit code is
    128 + it). Installed only in the main thread (signal handlers cannot be set elsewhere)."""

    SIGNALS = tuple(
        getattr(signal, name)
        for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGXCPU")
        if hasattr(signal, name)
    )

    def __init__(self, log: Callable[[str], None]):
        self.requested = False  # asked while frames were still streaming
        self.exporting = False
        self.aborted = False  # a second signal came (its KeyboardInterrupt may have been swallowed)
        self.signum: int | None = None
        self._asked_during_export = False
        self._log = log
        self._previous = {}
        self._unraisable = None
        if threading.current_thread() is threading.main_thread():
            # A signal the caller ignores stays ignored: `nohup` (SIGHUP), a script's
            # background job (SIGINT) must not stop the run.
            taken = [s for s in self.SIGNALS if signal.getsignal(s) is not signal.SIG_IGN]
            self._previous = {s: signal.signal(s, self._handle) for s in taken}
            # A signal that lands in a garbage-collection or __del__ callback has its
            # KeyboardInterrupt swallowed there ("Exception ignored in ...", a traceback on
            # stderr): say nothing, and `check` raises it again at the next safe point.
            self._unraisable = sys.unraisablehook
            sys.unraisablehook = self._swallowed

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum or signal.SIGINT).name

    def _handle(self, signum, frame):
        again = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        if self.signum is not None and signum == getattr(signal, "SIGXCPU", None):
            return  # the kernel sends it every second past the soft CPU limit: it asks once, never aborts
        if self.signum is None:
            self.signum = signum
        if self.requested or self._asked_during_export:
            self.aborted = True
            raise self._abort()
        if self.exporting:
            self._asked_during_export = True
            self._log(f"\n{self.signal_name}: the frames are all done; finishing the export ({again} again to abort)")
            return
        self.requested = True
        self._log(f"\n{self.signal_name}: finishing the chunk in flight, then exporting ({again} again to abort)")

    def _abort(self) -> KeyboardInterrupt:
        aborted = KeyboardInterrupt()
        aborted.signum = self.signum  # the exit code is 128 + the first signal's number
        return aborted

    def _swallowed(self, unraisable) -> None:
        if not (self.aborted and isinstance(unraisable.exc_value, KeyboardInterrupt)):
            (self._unraisable or sys.__unraisablehook__)(unraisable)

    def check(self) -> None:
        """Raises the abort a second signal asked for, if it was swallowed where it landed."""
        if self.aborted:
            raise self._abort()

    def __call__(self) -> bool:
        self.check()
        return self.requested

    def restore(self) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        self._previous = {}
        if self._unraisable is not None:
            sys.unraisablehook, self._unraisable = self._unraisable, None
