"""Stopping a run when asked: SIGTERM (a pod deleted, a spot preemption, `docker stop`) and SIGINT (Ctrl-C).

The first signal is a request: the training loop (evoctl.training.run) sees it at the next unit boundary, the unit
in flight having finished, checkpoints the last completed unit and raises `Interrupted`. A second signal ends the
process at once, whatever the main thread is doing, losing only the work since the newest checkpoint on disk
(checkpoint files appear atomically, so none is ever half written).

The main thread may sit in a long call into XLA (a unit running, a compile waited for), where Python's own signal
handlers do not run until it returns. The signals are also counted by a thread that reads them from the signal
module's wakeup fd, which the C-level handler writes at once, so a second signal is seen there without waiting for
the main thread.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
from typing import Callable

SIGNALS = (signal.SIGTERM, signal.SIGINT)


def exit_status(signum: int) -> int:
    """The shell's status of a process ended by `signum`: 143 for SIGTERM, 130 for SIGINT."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class Interrupted(Exception):
    """Training stopped on request at a unit boundary, the state of the last completed unit checkpointed
    (`checkpoint`: its file, None when the run stopped before its first state)."""

    def __init__(self, signum: int, units_done: int, units_total: int, checkpoint=None):
        super().__init__(f"stopped by {signal_name(signum)} after unit {units_done}/{units_total}")
        self.signum, self.units_done, self.units_total, self.checkpoint = signum, units_done, units_total, checkpoint


def _exit_at_once(signum: int) -> None:
    os._exit(exit_status(signum))


class StopSignals:
    """While installed, SIGTERM and SIGINT request a stop instead of ending the process; calling the object returns
    the first such signal's number (None while none came), which is what `Run.train(should_stop=...)` polls. The
    second signal calls `exit_now(signum)` once, which ends the process (default: `os._exit(128 + signum)`); it may
    run in a thread other than the main one. Install (and uninstall) from the main thread; `install` again after
    something else replaced the handlers (Ray's `ray.init` sets its own SIGTERM handler)."""

    def __init__(self, exit_now: Callable[[int], None] | None = None):
        self.exit_now = exit_now or _exit_at_once
        self.received: int | None = None
        self._counts = {"handler": 0, "watcher": 0}
        self._exiting = False
        self._lock = threading.Lock()
        self._previous: dict[int, object] = {}
        self._wakeup: tuple[socket.socket, socket.socket] | None = None  # (the watcher's end, the wakeup fd's)
        self._old_wakeup = -1

    def __call__(self) -> int | None:
        return self.received

    def install(self) -> "StopSignals":
        for signum in SIGNALS:
            previous = signal.signal(signum, self._handler)
            self._previous.setdefault(signum, previous)
        if self._wakeup is None:
            reader, writer = socket.socketpair()
            writer.setblocking(False)
            try:
                self._old_wakeup = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
            except (ValueError, OSError):  # not the main thread, or no wakeup fd here: the handler alone counts
                reader.close()
                writer.close()
                return self
            self._wakeup = (reader, writer)
            threading.Thread(target=self._watch, args=(reader,), name="evoctl-signals", daemon=True).start()
        return self

    def uninstall(self) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        self._previous.clear()
        if self._wakeup is not None:
            signal.set_wakeup_fd(self._old_wakeup)
            reader, writer = self._wakeup
            self._wakeup = None
            writer.close()  # the watcher reads the end, closes its side and ends

    def __enter__(self) -> "StopSignals":
        return self.install()

    def __exit__(self, *exc) -> None:
        self.uninstall()

    # Each path sees every signal (the watcher from the wakeup fd, the handler in the main thread, later, and once
    # for several of one kind that came while the main thread was away): each counts on its own, and either one
    # seeing a second signal ends the process.
    def _handler(self, signum, frame) -> None:
        self._count("handler", signum)

    def _watch(self, reader: socket.socket) -> None:
        with reader:
            while True:
                try:
                    data = reader.recv(64)
                except OSError:
                    return
                if not data:
                    return
                for signum in data:
                    if signum in SIGNALS:
                        self._count("watcher", signum)

    def _count(self, path: str, signum: int) -> None:
        with self._lock:
            self._counts[path] += 1
            if self.received is None:
                self.received = signum
            again = self._counts[path] > 1 and not self._exiting
            self._exiting = self._exiting or again
        if again:
            self.exit_now(signum)


def flush_and_exit(status: int) -> None:
    """End the process now, without Python's shutdown (no wait for daemon threads, among them XLA compiles that
    would abort it): stdout and stderr flushed first."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - exiting regardless
            pass
    os._exit(status)
