"""Shared fixtures. JAX compile time dominates on CPU, so environments and compiled rollouts are built once per
session, and a persistent compilation cache (EVOCTL_JAX_CACHE, default a temp folder) serves reruns."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import evoctl  # noqa: E402,F401  (its XLA flags, set before JAX's backend starts)
import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_platforms", "cpu")
_CACHE = os.environ.get("EVOCTL_JAX_CACHE", os.path.join(tempfile.gettempdir(), "evoctl-jax-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
from evoctl.runtime.environment import use_compilation_cache  # noqa: E402

# As the CLI sets it: one spelling of the directory, CPU keys that do not name it, and every compile kept (the small
# ones would otherwise compile again in every test process: docs/performance.md 4.6).
use_compilation_cache()
# `evoctl` subprocesses use it, not ~/.cache
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", jax.config.jax_compilation_cache_dir)


@pytest.fixture(scope="session")
def reacher():
    from evoctl.envs import Reacher1D

    return Reacher1D()


@pytest.fixture(scope="session")
def safety():
    from evoctl.envs import SafetyReacher

    return SafetyReacher()


def constant_policy(params, obs, key):
    """A policy whose 'parameters' are the action itself: one compiled rollout serves every target."""
    return params


# The longest test files first (by their measured time on 2 CPU cores, compiles included): pytest-xdist hands whole
# files (`--dist loadfile`) to its workers in collection order (`--no-loadscope-reorder`: not by test count), so a
# long file collected last would run alone at the end while the other worker idles. Longest-first packs the two
# workers to within the shortest files.
LONGEST_FIRST = ("test_brax_suite.py", "test_service.py", "test_suite_rewards.py", "test_evocontrol.py",
                 "test_seeds.py", "test_envs.py", "test_report.py", "test_cli.py", "test_checkpoint_format.py",
                 "test_suite_native.py", "test_ppo.py", "test_gpu_determinism.py", "test_control.py",
                 "test_suite_training.py", "test_low_ppo.py", "test_pgpe.py", "test_programs.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's own order is kept
