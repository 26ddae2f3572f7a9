"""The Brax suite (Table 3) under evoctl: every env builds, resets and steps under the bi-level rollout; every method
and every beta_NN variant runs on some suite env; alpha = 1 is the PD rollout bitwise on Ant. (Rewards and
terminations: test_suite_rewards.py.)

Compiling an MJX env takes 5-30 s on 2 CPU cores, so each env is compiled for one short episode shape, and each
method and variant is covered once (the full env x method matrix is `test_every_method_on_every_env`, marked slow).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from suite_helpers import EPISODE, beta_for, config, traces

from evoctl.config import ENVS, METHODS, VARIANTS
from evoctl.control.methods import build_bilevel
from evoctl.envs import ENV_NAMES, SUITE, build_env

EPISODES = 2

# Each suite env once, each method and each variant at least once.
COMBOS = [
    ("ant", "evocontrol", "full_state"),
    ("halfcheetah", "evocontrol", "residual_state"),
    ("hopper", "evocontrol", "target_proprio"),
    ("humanoid", "evocontrol", "target"),
    ("humanoidstandup", "pd_delta", "full_state"),
    ("inverted_pendulum", "evocontrol", "learned_gains"),
    ("inverted_pendulum", "torque_lf", "full_state"),
    ("inverted_double_pendulum", "pd_velocity", "full_state"),
    ("inverted_double_pendulum", "random", "full_state"),
    ("pusher", "evocontrol", "delta_position"),
    ("reacher", "pd_int_velocity", "full_state"),
    ("reacher", "pd_position", "full_state"),
    ("walker2d", "torque_hf", "full_state"),
]


@pytest.fixture(scope="module")
def suite_envs():
    """One instance of each suite env at EPISODE steps, shared by every bi-level build of this module."""
    return {name: build_env(name, EPISODE) for name in SUITE}


def test_the_registry_and_the_config_name_the_same_envs():
    assert ENV_NAMES == ENVS and len(SUITE) == 10
    assert {e for e, _, _ in COMBOS} == set(SUITE)
    assert {m for _, m, _ in COMBOS} == set(METHODS)
    assert {v for _, m, v in COMBOS if m == "evocontrol"} == set(VARIANTS)


@pytest.mark.parametrize("env_name,method,variant", COMBOS)
def test_suite_env_runs_under_the_bilevel_rollout(env_name, method, variant, suite_envs):
    env = suite_envs[env_name]
    bl = build_bilevel(config(env_name, method, variant), env=env)
    n = env.joints.n
    assert n == env.action_size == env.mj_model.nu and env.describe()["dt"] == 0.002
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    assert state.obs.shape == (env.observation_size,)  # the declared size is the real one
    actions = jnp.stack([jnp.full((n,), 0.5), jnp.full((n,), -0.5)])
    tr = traces(bl, actions, beta_for(bl, 0.5))
    assert tr["u"].shape == (EPISODES, EPISODE, n) and tr["q"].shape == (EPISODES, EPISODE, n)
    assert tr["high_level_action"].shape == (EPISODES, math.ceil(EPISODE / bl.G), n)
    assert np.all(tr["u"] >= env.joints.ctrl_low - 1e-6) and np.all(tr["u"] <= env.joints.ctrl_high + 1e-6)
    active = tr["active"]
    assert np.all(np.isfinite(tr["reward"][active])) and np.all(tr["reward"][~active] == 0)
    assert active[:, 0].all() and np.all(np.diff(active.astype(int), axis=1) <= 0)  # once over, over
    moved = np.abs(tr["q"][:, -1] - tr["q"][:, 0]).max()
    assert moved > 1e-3, "the controller should move the joints"
    if method != "random":  # the two constant actions give two different episodes
        assert not np.array_equal(tr["u"][0], tr["u"][1])


def test_alpha_one_is_the_pd_rollout_bitwise_on_ant(suite_envs):
    env = suite_envs["ant"]
    blended = build_bilevel(config("ant", "evocontrol", "full_state"), env=env)
    pd_only = build_bilevel(config("ant", "pd_position"), env=env)
    assert blended.law == pd_only.law == "position"
    actions = jnp.stack([jnp.linspace(-0.8, 0.8, 8), jnp.linspace(0.6, -0.6, 8)])
    at_one = traces(blended, actions, beta_for(blended, 1.0))
    reference = traces(pd_only, actions, pd_only.no_beta())
    for name in ("q", "qd", "u", "reward", "active"):
        assert np.array_equal(at_one[name], reference[name]), name
    assert np.ptp(reference["q"]) > 0.1


@pytest.mark.slow
@pytest.mark.parametrize("env_name", list(SUITE))
@pytest.mark.parametrize("method,variant", [("evocontrol", v) for v in VARIANTS] +
                         [(m, "full_state") for m in METHODS if m != "evocontrol"])
def test_every_method_on_every_env(env_name, method, variant, suite_envs):
    """The whole matrix (130 compiles: 20 min on 2 CPU cores, `pytest -m slow`); CI runs the COMBOS above."""
    env = suite_envs[env_name]
    bl = build_bilevel(config(env_name, method, variant), env=env)
    tr = traces(bl, jnp.stack([jnp.full((env.action_size,), 0.3)]), beta_for(bl, 0.5))
    assert np.all(np.isfinite(tr["reward"])) and np.all(np.abs(tr["u"]) <= np.abs(env.joints.ctrl_high) + 1e-6)
