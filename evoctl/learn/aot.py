"""Compiling a run's units ahead of time, in background threads, so later units compile while earlier ones run.

XLA compiles outside the GIL, so a thread that lowers and compiles the ES evaluation while the main thread runs the
PPO phase takes that compile off the run's critical path (on a GPU host, tens of seconds of a cold start).
"""

from __future__ import annotations

import threading
from concurrent.futures import Future
from typing import Callable


def in_background(fn: Callable) -> Future:
    """Run `fn()` in a daemon thread (a compile still running when the user stops the run must not hold up exit)."""
    future: Future = Future()

    def work():
        try:
            future.set_result(fn())
        except BaseException as err:  # noqa: BLE001 - handed to whoever waits for the result
            future.set_exception(err)

    threading.Thread(target=work, name="evoctl-compile", daemon=True).start()
    return future


class BackgroundCompiled:
    """A jitted function that can be compiled for one signature ahead of time. Calls with that signature run the
    compiled executable (waiting for it if it is still compiling; a failed compile raises there); calls with any other
    signature go through jit. Both run the same XLA program, so the results are the same bits."""

    def __init__(self, jitted):
        self.jitted = jitted
        self._compiled: Future | None = None

    def compile_in_background(self, abstract_args: Callable[[], tuple]) -> Future:
        """Start compiling for the signature `abstract_args()` gives (arrays or jax.ShapeDtypeStruct trees; it is
        called in the background thread, so it may wait for other background work). Idempotent."""
        if self._compiled is None:
            self._compiled = in_background(lambda: self.jitted.lower(*abstract_args()).compile())
        return self._compiled

    def __call__(self, *args):
        if self._compiled is not None:
            compiled = self._compiled.result()
            try:
                return compiled(*args)
            except TypeError:  # not the signature compiled for (jax checks it before running anything)
                pass
        return self.jitted(*args)

    def __getattr__(self, name):  # lower, trace, __wrapped__, ...: the jitted function's
        return getattr(self.jitted, name)
