"""evoctl: EvoControl (a PPO high-level policy guiding a PGPE-evolved 500 Hz low-level controller) as a service."""

import logging
import os
import warnings

__version__ = "0.1.0"

# Quiet known-harmless noise from the stack: brax's maintenance notice and deprecations, MJX's optional-backend probe.
warnings.filterwarnings("ignore", module=r"brax\..*")
warnings.filterwarnings("ignore", message=r".*Brax System, piplines.*")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# No run-to-run variation on a GPU either: without this flag XLA's GPU scatter-adds (MJX's segment sums) use
# atomics, whose order varies. It keeps autotuning, so two processes that compile a unit each (a cleared cache,
# another host) can still pick other kernels; --xla_gpu_deterministic_ops=true (in XLA_FLAGS) rules that out too,
# at autotuning's cost. Ray actors inherit these flags (service.workers.actor_env). CPUs ignore both.
if "deterministic_ops" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_gpu_exclude_nondeterministic_ops=true".strip()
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
