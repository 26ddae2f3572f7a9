"""Background compiling: the signature compiled ahead of time runs that executable, others go through jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoctl.runtime.compile import BackgroundCompiled


def test_compiled_signature_is_used_and_others_fall_back_to_jit():
    traces = []

    def f(x, tree):
        traces.append(x.shape)
        return jnp.sin(x) * tree["scale"]

    fn = BackgroundCompiled(jax.jit(f))
    abstract = (jax.ShapeDtypeStruct((3,), jnp.float32), {"scale": jax.ShapeDtypeStruct((), jnp.float32)})
    fn.compile_in_background(lambda: abstract).result(timeout=60)
    assert traces == [(3,)]

    x, tree = np.arange(3, dtype=np.float32), {"scale": np.float32(2.0)}
    out = fn(x, tree)
    assert traces == [(3,)] and fn.jitted._cache_size() == 0, "the ahead-of-time executable ran, nothing retraced"
    np.testing.assert_allclose(np.asarray(out), np.sin(x) * 2.0, rtol=1e-6)

    fn(np.arange(4, dtype=np.float32), tree)  # another shape: jit compiles it as usual
    assert traces[-1] == (4,) and fn.jitted._cache_size() == 1


def test_a_failed_background_compile_raises_at_the_call():
    def broken(x):
        raise ValueError("cannot trace this")

    fn = BackgroundCompiled(jax.jit(broken))
    fn.compile_in_background(lambda: (jax.ShapeDtypeStruct((2,), jnp.float32),))
    with pytest.raises(ValueError, match="cannot trace this"):
        fn(np.zeros(2, np.float32))


def test_lowering_runs_one_at_a_time_in_the_order_asked():
    import threading
    import time

    from evoctl.runtime.compile import _Serial

    serial, order, active, overlaps = _Serial(), [], [0], []
    lock = threading.Lock()

    def task(i):
        def run():
            with lock:
                active[0] += 1
                overlaps.append(active[0])
            time.sleep(0.02)
            order.append(i)
            with lock:
                active[0] -= 1
            return i

        return run

    futures = [serial.submit(task(i)) for i in range(5)]
    assert [f.result(timeout=10) for f in futures] == list(range(5))
    assert order == list(range(5)) and max(overlaps) == 1
