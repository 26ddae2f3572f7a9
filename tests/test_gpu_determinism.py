"""A GPU run is the same bits every time without XLA's determinism flags: no floating-point scatter-add in any of
a run's compiled units depends on the order of its updates (see scatter_order.py). This is what lets evoctl leave
XLA's GPU defaults alone: `--xla_gpu_exclude_nondeterministic_ops=true` made a paper-sized ES generation 3x slower
on an NVIDIA H200 (0.957 s against 0.322 s; benchmarks/results/profile_es-ops-*-NVIDIA_H200.json, docs/performance.md).
Every environment in the registry is checked here too; one that fails needs that flag for exact resumes on a GPU."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scatter_order import scatter_adds

from evoctl.config import load_config
from evoctl.envs import ENV_NAMES, SUITE, build_env
from evoctl.runtime.units import units_for

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"


def test_the_check_tells_order_dependent_scatter_adds_from_safe_ones():
    def verdicts(fn, x=jnp.arange(1.0, 4.0)):
        return [r.order_independent for r in scatter_adds(fn, x)]

    three = np.array([0, 0, 0])
    assert verdicts(lambda u: jnp.zeros(2).at[three].add(u)) == [False]  # three updates onto one element
    assert verdicts(lambda u: jnp.ones(2).at[three[:2]].add(u[:2])) == [False]  # two onto a non-zero value
    assert verdicts(lambda u: jnp.zeros(2).at[jnp.argsort(u)[:2] * 0].add(u[:2])) == [False]  # indices from data
    assert verdicts(lambda u: jnp.zeros(2).at[three[:2]].add(u[:2])) == [True]  # two onto zero: same sum any order
    assert verdicts(lambda u: jnp.ones(3).at[np.array([2, 0, 1])].add(u)) == [True]  # one each
    assert verdicts(lambda u: jnp.zeros(2, jnp.int32).at[three].add(u.astype(jnp.int32))) == [True]  # exact
    # Inside a vmap, a scan and a nested jit: batch elements never share a destination.
    nested = jax.vmap(lambda u: jax.lax.scan(lambda c, _: (jax.jit(lambda c: c.at[three[:2]].add(1.0))(c), None),
                                             jnp.zeros(2), None, length=3)[0])
    assert [r.max_updates for r in scatter_adds(nested, jnp.zeros((5, 2)))] == [2]
    windowed = jax.vmap(lambda u: jnp.zeros((2, 3)).at[three].add(jnp.ones((3, 3))))
    assert [r.max_updates for r in scatter_adds(windowed, jnp.zeros(4))] == [3]


@pytest.mark.parametrize("env", ["reacher1d", "safety_reacher"])
def test_no_unit_of_a_run_sums_in_an_order_a_gpu_could_change(env):
    cfg = load_config(TINY, [f"env={env}"])
    u = units_for(cfg)
    state = u.state_shapes()
    es = jax.eval_shape(u.ec.es_inputs, state)
    units = {
        "ppo_episode_starts": (u.ppo_episode_starts, (state,)),
        "ppo_update": (u.ppo_step, (state, jax.eval_shape(u.ppo_episode_starts.jitted, state))),
        "evaluate_chunk": (u.evaluate_chunk, (es["center"], es["std"], es["gen_key"],
                                              np.arange(u.ec.chunk_size, dtype=np.int32), es["rho_params"],
                                              es["alpha"])),
        "tell": (u.tell, (state, jnp.zeros(cfg.es.pop_size))),
    }
    for name, (unit, args) in units.items():
        found = scatter_adds(unit.jitted, *args)
        assert found or name == "tell", name  # MJX's segment sums are there to be checked
        unsafe = [r for r in found if not r.order_independent]
        assert not unsafe, (name, unsafe)


@pytest.mark.parametrize("env", [name for name in ENV_NAMES if name in SUITE])
def test_no_suite_env_sums_in_an_order_a_gpu_could_change(env):
    """Every scatter-add a unit holds beyond the controller's and PPO's own (checked above) comes from the env's
    reset and step: those, for each suite env (tracing whole units costs ~25 s an env on 2 CPU cores)."""
    e = build_env(env, 32)
    state = jax.eval_shape(e.reset, jax.random.PRNGKey(0))
    for name, (fn, args) in {"reset": (e.reset, (jax.random.PRNGKey(0),)),
                             "step": (e.step, (state, jnp.zeros(e.action_size)))}.items():
        found = scatter_adds(fn, *args)
        assert found, name  # MJX's segment sums are there to be checked
        unsafe = [r for r in found if not r.order_independent]
        assert not unsafe, (name, unsafe)
