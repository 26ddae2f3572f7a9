"""Counting JAX's persistent compilation cache lookups: how many compiles asked the cache and how many it served
(JAX's own monitoring events, recorded in whichever thread compiles)."""

from __future__ import annotations

import contextlib

import jax

ASKED = "/jax/compilation_cache/compile_requests_use_cache"
SERVED = "/jax/compilation_cache/cache_hits"


@contextlib.contextmanager
def persistent_cache_lookups():
    """{"asked": n, "served": m} for the compiles inside the block; a miss is asked - served."""
    counts = {"asked": 0, "served": 0}

    def listen(event, **_):
        if event == ASKED:
            counts["asked"] += 1
        elif event == SERVED:
            counts["served"] += 1

    jax.monitoring.register_event_listener(listen)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_listener(listen)


@contextlib.contextmanager
def every_compile_kept():
    """JAX's persistent cache keeps every compile inside the block, however short (as the CLI's cache does): a
    program's second lookup then finds it whatever this machine's compile times are."""
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        yield
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
