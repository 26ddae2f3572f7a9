"""Compiling a run's units ahead of time, in background threads, so later units compile while earlier ones run.

XLA compiles outside the GIL, so a thread that lowers and compiles the ES evaluation while the main thread runs the
PPO phase takes that compile off the run's critical path (the longest compile of a cold start). Where a
program cache is configured (evoctl.runtime.programs), a unit's lowered program comes from disk and tracing is
skipped too.
"""

from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from typing import Callable

import jax

from evoctl.runtime.programs import NotExportable, Program, ProgramCache, export_flat, rebuild


_RUNNING: set[Future] = set()  # background work not finished yet (`background_work_running`)
_RUNNING_LOCK = threading.Lock()


def _track(future: Future) -> Future:
    with _RUNNING_LOCK:
        _RUNNING.add(future)

    def done(f):
        with _RUNNING_LOCK:
            _RUNNING.discard(f)

    future.add_done_callback(done)
    return future


def background_work_running() -> bool:
    """Whether a compile or a lowering started here is still running. A process must not go through Python's
    shutdown while one is (XLA's compile in a daemon thread aborts it): it waits for them, or ends with os._exit."""
    with _RUNNING_LOCK:
        return bool(_RUNNING)


def in_background(fn: Callable) -> Future:
    """Run `fn()` in a daemon thread (a compile still running when the user stops the run must not hold up exit)."""
    future: Future = _track(Future())

    def work():
        try:
            future.set_result(fn())
        except BaseException as err:  # noqa: BLE001 - handed to whoever waits for the result
            future.set_exception(err)

    threading.Thread(target=work, name="evoctl-compile", daemon=True).start()
    return future


class _Serial:
    """Functions run one at a time, in the order submitted, by one daemon thread. Tracing and lowering are Python and
    hold the GIL: run side by side they only slow each other down, so they queue here, the unit needed first at the
    head, and each unit's XLA compile (which releases the GIL) starts as soon as its lowering is done."""

    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def submit(self, fn: Callable) -> Future:
        future: Future = _track(Future())
        self._queue.put((fn, future))
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="evoctl-lower", daemon=True)
                self._thread.start()
        return future

    def _run(self):
        while True:
            fn, future = self._queue.get()
            try:
                future.set_result(fn())
            except BaseException as err:  # noqa: BLE001 - handed to whoever waits for the result
                future.set_exception(err)


LOWERING = _Serial()


class Once:
    """`fn()` computed at most once, by whichever thread asks first; the others wait for it."""

    def __init__(self, fn: Callable):
        self._fn, self._lock, self._done, self._value = fn, threading.Lock(), False, None

    def __call__(self):
        with self._lock:
            if not self._done:
                self._value, self._done = self._fn(), True
            return self._value


class _FlatExecutable:
    """A compiled exported program (flat arrays -> flat arrays), called with and returning pytrees."""

    def __init__(self, program: Program, state_treedef: Callable | None, name: str = "call"):
        self.program = program
        self.state_treedef = state_treedef

        def unit(*leaves):
            return program.exported.call(*leaves)

        # Named after the unit (`jit_ppo_update`, not every unit's `jit_call`): JAX's compile log and cache files say
        # which unit compiled or was found.
        unit.__name__ = unit.__qualname__ = name
        self.compiled = jax.jit(unit).lower(*program.exported.in_avals).compile()

    def __call__(self, *args):
        leaves = jax.tree_util.tree_leaves(args)
        if len(leaves) != len(self.program.exported.in_avals):
            raise TypeError("not the signature this program was exported for")
        out = self.compiled(*leaves)  # raises TypeError for other shapes or dtypes
        out_tree = rebuild(self.program.output, [jax.tree_util.tree_structure(a) for a in args], self.state_treedef)
        return jax.tree_util.tree_unflatten(out_tree, out)


class BackgroundCompiled:
    """A jitted function compiled for one signature: ahead of time, in the background (`compile_in_background`), or
    at its first call. Calls with that signature run the compiled executable (waiting for it if it is still compiling;
    a failed compile raises there); calls with any other signature go through jit.

    With a `name`, and a program cache configured (`ProgramCache.default`), the program is the one stored under
    (name, key()) when there is one, else it is exported and stored: a warm process skips tracing. Cold or warm, it
    is the same program. `state_treedef()` gives the run state's structure, for outputs that are a state but match
    no argument (the initial state)."""

    def __init__(self, jitted, name: str | None = None, key: Callable[[], str] | None = None,
                 state_treedef: Callable | None = None):
        self.jitted = jitted
        self.name, self.key, self.state_treedef = name, key, state_treedef
        self._compiled: Future | None = None
        self._lock = threading.Lock()

    def compile_in_background(self, abstract_args: Callable[[], tuple]) -> Future:
        """Start compiling for the signature `abstract_args()` gives (arrays or jax.ShapeDtypeStruct trees; it is
        called in the background, so it may wait for other background work, and it is not called at all when the
        program comes from the cache). Lowering waits its turn in `LOWERING`; XLA's compile runs in a thread of its
        own. Idempotent."""
        with self._lock:
            if self._compiled is None:
                lowered = LOWERING.submit(lambda: self._lower(abstract_args))
                self._compiled = in_background(lambda: self._finish(lowered.result()))
            return self._compiled

    def _lower(self, abstract_args: Callable[[], tuple]):
        """The program (stored, or exported now and stored), or without a program cache jax's Lowered. Python,
        holding the GIL."""
        programs = ProgramCache.default() if self.name is not None else None
        if programs is None:
            return self.jitted.lower(*abstract_args())
        key = self.key() if self.key is not None else ""
        program = programs.load(self.name, key)
        if program is None:
            args = abstract_args()
            try:
                program = export_flat(self.jitted, args, self.state_treedef)
            except NotExportable:
                return self.jitted.lower(*args)
            programs.store(self.name, key, program)
        return program

    def _finish(self, lowered):
        """XLA's compile (mostly outside the GIL)."""
        if isinstance(lowered, Program):
            return _FlatExecutable(lowered, self.state_treedef, self.name)
        return lowered.compile()

    def __call__(self, *args):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args)):
            return self.jitted(*args)  # called inside a trace (eval_shape, another jit): that trace's program
        if self._compiled is None and self.name is not None and ProgramCache.default() is not None:
            with self._lock:  # the first call compiles its own signature through the program cache
                if self._compiled is None:
                    self._compiled = Future()
                    try:
                        self._compiled.set_result(self._finish(self._lower(lambda: args)))
                    except BaseException as err:  # noqa: BLE001 - raised below, and at every later call
                        self._compiled.set_exception(err)
        if self._compiled is not None:
            compiled = self._compiled.result()
            try:
                return compiled(*args)
            except TypeError:  # not the signature compiled for (jax checks it before running anything)
                pass
        return self.jitted(*args)

    def __getattr__(self, name):  # lower, trace, __wrapped__, ...: the jitted function's
        return getattr(self.jitted, name)


class Chained:
    """`second(first(*args))` as one unit of work, made of two compiled units that keep their own programs."""

    def __init__(self, first: BackgroundCompiled, second: BackgroundCompiled):
        self.first, self.second = first, second

    def __call__(self, *args):
        return self.second(self.first(*args))

    def compile_in_background(self, abstract_args: Callable[[], tuple]) -> list[Future]:
        return [self.first.compile_in_background(abstract_args),
                self.second.compile_in_background(lambda: (jax.eval_shape(self.first.jitted, *abstract_args()),))]


class WithArgs:
    """`unit(*args)` as a call without arguments (the initial state from the run's seeds), compiled for `args`."""

    def __init__(self, unit, *args):
        self.unit, self.args = unit, args

    def __call__(self):
        return self.unit(*self.args)

    def compile_in_background(self, abstract_args: Callable[[], tuple]):
        """`unit`'s compiles for `args` (`abstract_args`, which gives no arguments, is not needed)."""
        return self.unit.compile_in_background(lambda: self.args)


class Composed:
    """`second(*args, first(*args))` as one unit of work, made of two compiled units that compile side by side and
    keep their own programs: for an input that is cheap to compute apart and costly to compile inside the unit
    that uses it (the PPO update's episode starts)."""

    def __init__(self, first: BackgroundCompiled, second: BackgroundCompiled):
        self.first, self.second = first, second

    def __call__(self, *args):
        return self.second(*args, self.first(*args))

    def compile_in_background(self, abstract_args: Callable[[], tuple]) -> list[Future]:
        """Both units' compiles, started (see `BackgroundCompiled.compile_in_background`)."""
        return [self.first.compile_in_background(abstract_args),
                self.second.compile_in_background(
                    lambda: (*abstract_args(), jax.eval_shape(self.first.jitted, *abstract_args())))]
