"""The process environment JAX runs in: the persistent compilation cache, a Ray actor's environment, and which
backend and devices JAX computes on."""

from __future__ import annotations

import functools
import os
from collections import Counter

import jax


def use_compilation_cache(environ=os.environ, config=None) -> str | None:
    """Turn on JAX's persistent compilation cache (and with it evoctl's program cache, evoctl.runtime.programs),
    so a second run of a config skips compiling. A cache already configured (e.g. by JAX_COMPILATION_CACHE_DIR) is
    kept; EVOCTL_COMPILATION_CACHE=off leaves it off; else $XDG_CACHE_HOME/evoctl/jax (~/.cache/evoctl/jax).
    Every compile is kept, the small ones too (a process compiles a couple of dozen small programs whose sum
    matters on a warm start), unless JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise. Ray actors inherit
    both (`actor_env`). `config` is jax.config unless a test passes a stand-in. Returns the cache directory."""
    config = jax.config if config is None else config
    path = config.jax_compilation_cache_dir
    if not path:
        if environ.get("EVOCTL_COMPILATION_CACHE", "").lower() in ("off", "0", "false", "no"):
            return None
        base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "evoctl", "jax")
        config.update("jax_compilation_cache_dir", path)
    # JAX's default, untouched (a test session, or a user, may have chosen another minimum).
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in environ and \
            config.jax_persistent_cache_min_compile_time_secs == 1.0:
        config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def actor_env(gpu: bool, single_thread: bool = True) -> dict[str, str]:
    """Environment of a JAX actor's process.

    Several JAX processes share a GPU or a host: no preallocation of GPU memory; on CPU, one Eigen thread per
    process, so N actors on N cores do not spin N thread pools each; the driver's XLA flags, as the user set them,
    so an actor compiles what the driver would; an actor that reserved no GPU runs JAX on the CPU even on a GPU
    node (else it would take GPU memory Ray gave to others). The driver's persistent compilation cache, if any, is
    shared, so actors on its host run the executable it compiled."""
    flags = os.environ.get("XLA_FLAGS", "").split()  # the driver's
    if not gpu and single_thread:
        flags.append("--xla_cpu_multi_thread_eigen=false")
    env = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false", "XLA_FLAGS": " ".join(flags)}
    if not gpu:
        env["JAX_PLATFORMS"] = "cpu"
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(jax.config.jax_persistent_cache_min_compile_time_secs)
    return env


@functools.cache
def runtime_info() -> dict:
    """The JAX this process computes on: {"backend": "gpu", "devices": ["cuda:0 NVIDIA H100 80GB HBM3", ...],
    "jax": "0.10.2"} (printed when a run starts, recorded in its checkpoints)."""
    devices = [f"{d.platform}:{d.id} {d.device_kind}" for d in jax.devices()]
    return {"backend": jax.default_backend(), "devices": devices, "jax": jax.__version__}


def runtime_line(info: dict | None = None) -> str:
    """`runtime_info` in one line: `jax 0.10.2 on gpu: 2 devices (2 x NVIDIA H100 80GB HBM3)`."""
    info = runtime_info() if info is None else info
    kinds = Counter(d.split(" ", 1)[-1] for d in info["devices"])
    n = len(info["devices"])
    line = f"jax {info['jax']} on {info['backend']}: {n} device{'s' if n != 1 else ''} (" + \
        ", ".join(f"{count} x {kind}" for kind, count in kinds.items()) + ")"
    if info["backend"] == "cpu":
        line += "; for a GPU install the gpu extra (pip install \".[gpu]\")"
    return line
