"""evoctl: EvoControl (a PPO high-level policy guiding a PGPE-evolved 500 Hz low-level controller) as a service."""

import logging
import os
import warnings

__version__ = "0.1.0"

# Quiet known-harmless noise from the stack: brax's maintenance notice and deprecations, MJX's optional-backend probe.
warnings.filterwarnings("ignore", module=r"brax\..*")
warnings.filterwarnings("ignore", message=r".*Brax System, piplines.*")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# XLA's GPU flags stay as the user sets them. No scatter-add in evoctl's programs depends on the order of its
# updates (tests/test_gpu_determinism.py), so XLA's atomics give the same bits every run; excluding
# nondeterministic ops (--xla_gpu_exclude_nondeterministic_ops=true) would slow the ES generation several times
# over for a guarantee these programs already have (docs/performance.md). Ray actors inherit the driver's XLA_FLAGS
# (runtime.environment.actor_env). XLA's CPU fusion emitters recompute every value a deep kinematic chain reads
# through a slice, at a cost that grows geometrically with the chain's depth: Pusher's 7-body arm is the worst case
# (benchmarks/pusher_profile.py, docs/performance.md), and compiles take longer. Off, trajectories agree to float32 rounding. Only the
# CPU backend reads the flag; it must be set before JAX starts its backend, and a user's own setting wins. jaxlib
# 0.11.2 does not know the flag, and XLA aborts the process on an unknown flag: set it only for a jaxlib before 0.11.


def _jaxlib_has_fusion_emitter_flag() -> bool:
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = (int(part) for part in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    return (major, minor) < (0, 11)


if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", "") and _jaxlib_has_fusion_emitter_flag():
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
logging.getLogger("absl").setLevel(logging.ERROR)

# mujoco.mjx prints "Failed to import warp" to stdout when the optional GPU-Warp backend is absent (we use MJX's
# JAX backend); keep stdout clean for `--json` consumers.
import contextlib as _contextlib  # noqa: E402
import io as _io  # noqa: E402

with _contextlib.redirect_stdout(_io.StringIO()):
    try:
        import mujoco.mjx  # noqa: F401
    except ImportError:  # pragma: no cover - surfaced properly where mjx is used
        pass
