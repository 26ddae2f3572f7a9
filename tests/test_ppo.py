"""Tests for evoctl.learn.ppo: truncation-aware GAE, learning on reacher1d, determinism. (PPO vmapped over seeds, as
a group of seeds trains it, is tests/test_seeds.py's.)

Compilation dominates on CPU, so every test that runs PPO shares one config (fixed shapes) and one jitted
`init` / `update`.
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# A persistent cache makes reruns cheap (the MJX step is most of the compile time).
jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", "/tmp/evoctl-jax-cache"))

from evoctl.config import from_dict  # noqa: E402
from evoctl.control.bilevel import HighLevelEnv  # noqa: E402
from evoctl.control.methods import build_bilevel  # noqa: E402
from evoctl.learn import ppo as P  # noqa: E402

# The small budget: 64 envs x 16 high-level steps per update, 87 updates (~90k high-level steps): trained -4.8 against
# the bar of -13.3 (random -24.6, the PD law on the true goal -2.0); 150k reached -3.1 at 1.7x the compute.
PPO_SMALL = {"num_envs": 64, "num_steps": 16, "num_minibatches": 4, "total_steps": 90_000}
EVAL_EPISODES = 64


# 1. GAE ---------------------------------------------------------------------------------------------------------


def test_gae_truncation_bootstraps_and_termination_does_not():
    gamma, lam = 0.9, 0.5  # gamma * lam = 0.45
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    values = np.array([0.5, 1.0, 1.5, 2.0, 2.5])
    # V(final_obs): step 1 ends its episode in a state worth 10 (not values[2], the next episode's start).
    next_values = np.array([1.0, 10.0, 2.0, 2.5, 3.0])
    done = np.array([0, 1, 0, 0, 0], bool)
    no_term = np.zeros(5, bool)

    # By hand. deltas = r + 0.9 * V(final_obs) - V:
    #   1 + 0.9 - 0.5 = 1.4,  2 + 9 - 1 = 10,  3 + 1.8 - 1.5 = 3.3,  4 + 2.25 - 2 = 4.25,  5 + 2.7 - 2.5 = 5.2
    # A4 = 5.2, A3 = 4.25 + 0.45 * 5.2 = 6.59, A2 = 3.3 + 0.45 * 6.59 = 6.2655, A1 = 10 (episode end: no A2),
    # A0 = 1.4 + 0.45 * 10 = 5.9
    adv_trunc = np.array([5.9, 10.0, 6.2655, 6.59, 5.2])
    # Terminated at step 1 instead: no bootstrap there, delta1 = 2 - 1 = 1, A1 = 1, A0 = 1.4 + 0.45 = 1.85.
    adv_term = np.array([1.85, 1.0, 6.2655, 6.59, 5.2])

    # Both cases at once, as two envs of a time-major (T, N) batch.
    col = lambda a, b: jnp.asarray(np.stack([a, b], axis=1), jnp.float32)  # noqa: E731
    adv, targets = P.gae(
        col(rewards, rewards),
        col(values, values),
        col(next_values, next_values),
        jnp.asarray(np.stack([no_term, done], axis=1)),
        jnp.asarray(np.stack([done, done], axis=1)),
        gamma,
        lam,
    )
    np.testing.assert_allclose(np.asarray(adv[:, 0]), adv_trunc, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(adv[:, 1]), adv_term, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(targets[:, 0]), adv_trunc + values, rtol=1e-6)
    assert abs(float(adv[1, 0] - adv[1, 1])) > 8.0  # truncation and termination are not the same thing


def test_running_stats_match_numpy_and_reward_return_resets():
    rng = np.random.default_rng(0)
    a, b = rng.normal(2.0, 3.0, (50, 4)), rng.normal(-1.0, 0.5, (30, 4))
    stats = P.RunningStats.create((4,)).update(jnp.asarray(a, jnp.float32)).update(jnp.asarray(b, jnp.float32))
    both = np.concatenate([a, b])
    np.testing.assert_allclose(np.asarray(stats.mean), both.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(stats.var), both.var(0), rtol=1e-3)

    rn = P.RewardNorm(P.RunningStats.create(), jnp.array([5.0, 5.0]))
    _, rn = rn.update(jnp.array([1.0, 1.0]), jnp.array([True, False]), 0.5)
    np.testing.assert_allclose(np.asarray(rn.ret), [0.0, 3.5])  # the env whose episode ended starts again at 0


# Shared PPO setup ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def setup():
    cfg = from_dict({"method": "pd_position", "ppo": PPO_SMALL})
    bilevel = build_bilevel(cfg)
    env = HighLevelEnv(bilevel)
    ppo = P.PPO(cfg.ppo, env)
    return {
        "bilevel": bilevel,
        "env": env,
        "beta": bilevel.no_beta(),
        "ppo": ppo,
        "init": jax.jit(ppo.init),
        "update": jax.jit(ppo.update),
    }


def test_an_ended_episode_goes_on_from_a_fresh_one_drawn_with_the_envs_own_key(setup):
    """The auto-reset, now that the starts are built apart (`episode_keys`): every step but the episode's last
    continues its episode; the last one continues from `init` of the key that step splits off the env's key."""
    env, bilevel, beta = setup["env"], setup["bilevel"], setup["beta"]
    steps = -(-bilevel.episode_steps // bilevel.G)  # 63: the last one runs the 8 low-level steps that remain
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))  # compiled: run eagerly, a reset compiles op by op
    starts = jax.jit(lambda k: jax.vmap(bilevel.init)(env.episode_keys(k, steps)))(state.key)
    step = jax.jit(env.step)
    action, rewards = jnp.full((env.action_size,), 0.3), 0.0
    for s in range(steps):
        before = state
        state = step(before, action, beta, jax.tree_util.tree_map(lambda x: x[s], starts))
        rewards += float(state.reward)
        if s < steps - 1:
            assert not bool(state.truncated) and int(state.carry.t) == (s + 1) * bilevel.G
    assert bool(state.truncated) and not np.array_equal(state.final_obs, state.obs)  # bootstraps from the end
    fresh = jax.jit(bilevel.init)(jax.random.split(before.key)[1])
    assert int(state.carry.t) == 0 and np.array_equal(state.obs, fresh.env_state.obs)
    assert np.array_equal(state.carry.env_state.pipeline_state.qpos, fresh.env_state.pipeline_state.qpos)
    assert np.array_equal(state.carry.env_state.pipeline_state.qvel, fresh.env_state.pipeline_state.qvel)
    for a, b in zip(jax.tree_util.tree_leaves(state.carry), jax.tree_util.tree_leaves(fresh)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)  # derived fields: another program's last bits
    assert float(state.episode_return) == 0.0
    np.testing.assert_allclose(float(state.returned_episode_return), rewards, rtol=1e-5)
    assert np.array_equal(state.key, jax.random.split(before.key)[0])


def _run(setup, seed, num_updates):
    state = setup["init"](jax.random.PRNGKey(seed))
    metrics = None
    for _ in range(num_updates):
        state, metrics = setup["update"](state, setup["beta"])
    return jax.block_until_ready(state), metrics


def _true_goal_policy(params, obs, key):
    """PD with the true goal: target angle atan2(goal_y, goal_x), decoded by `position` as a * 3.13."""
    return (jnp.arctan2(obs[3], obs[2]) / 3.13)[None]


# 2. Learning --------------------------------------------------------------------------------------------------


def test_ppo_pd_position_learns_reacher1d(setup):
    ppo, bilevel, beta = setup["ppo"], setup["bilevel"], setup["beta"]
    n = ppo.num_updates(PPO_SMALL["total_steps"])
    assert n == PPO_SMALL["total_steps"] // (64 * 16)

    t0 = time.time()
    state, metrics = _run(setup, 0, n)
    train_s = time.time() - t0
    assert int(state.update_step) == n
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics

    # One compiled evaluator for the three policies: a traced mode picks which one acts.
    trained = ppo.policy(deterministic=True)
    random_params = P.random_params(setup["env"].action_size)

    def which(pp, obs, key):
        mode, policy_params = pp
        return jnp.select(
            [mode == 0, mode == 1],
            [P.random_policy(random_params, obs, key), trained(policy_params, obs, key)],
            _true_goal_policy(None, obs, key),
        )

    evaluate = jax.jit(jax.vmap(lambda k, pp: bilevel.episode_return(k, which, pp, beta), in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(1234), EVAL_EPISODES)
    pp = ppo.policy_params(state)
    r_random, r_trained, r_goal = (float(jnp.mean(evaluate(keys, (jnp.int32(m), pp)))) for m in range(3))
    print(
        f"\nreacher1d pd_position, {n} updates ({n * 1024} high-level steps, {train_s:.0f} s incl. compile): "
        f"random {r_random:.3f}  trained {r_trained:.3f}  PD-true-goal {r_goal:.3f}"
    )
    assert r_goal > r_random + 5.0  # sanity: the task is not trivial
    assert r_trained > r_random + 0.5 * (r_goal - r_random)


# 3. Determinism -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_runs(setup):
    """Two updates from seeds 0, 0 (again) and 1, and seed 0's initial state, with the compiled init / update."""
    return [_run(setup, seed, 2)[0] for seed in (0, 0, 1)] + [_run(setup, 0, 0)[0]]


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_same_seed_is_bitwise_identical_and_seeds_differ(short_runs):
    a, a_again, b, a_init = short_runs
    assert all(np.array_equal(x, y) for x, y in zip(_leaves(a.params), _leaves(a_again.params)))
    assert np.array_equal(np.asarray(a.env_state.obs), np.asarray(a_again.env_state.obs))
    assert np.array_equal(np.asarray(a.obs_norm.var), np.asarray(a_again.obs_norm.var))
    assert not all(np.array_equal(x, y) for x, y in zip(_leaves(a.params), _leaves(b.params)))
    # The policy did move in two updates (else "identical" would be vacuous).
    assert not all(np.array_equal(x, y) for x, y in zip(_leaves(a.params), _leaves(a_init.params)))
