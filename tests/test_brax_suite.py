"""The Brax suite (Table 3) under evoctl: every env builds, resets and steps under the bi-level rollout; every method
and every beta_NN variant runs on some suite env; the action penalty is gone from every reward; alpha = 1 is the
PD rollout bitwise on Ant; a termination ends the episode for ES fitness and for PPO, inside a G-step window too.

Compiling an MJX env takes 5-30 s on 2 CPU cores, so each env is compiled for one short episode shape, and each
method and variant is covered once (the full env x method matrix is `test_every_method_on_every_env`, marked slow).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from conftest import constant_policy

from evoctl.config import ENVS, METHODS, VARIANTS, from_dict
from evoctl.control.bilevel import BetaParams, HighLevelEnv
from evoctl.control.methods import build_bilevel
from evoctl.envs import ENV_NAMES, SUITE, build_env

EPISODE = 40  # low-level steps: 3 high-level steps at G = 16, the last one 8 steps long
EPISODES = 2
HIDDEN = 16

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


def config(env: str, method: str = "evocontrol", variant: str = "full_state", steps: int = EPISODE):
    return from_dict({"env": env, "method": method, "variant": variant, "control": {"episode_steps": steps},
                      "es": {"hidden": HIDDEN}})


@pytest.fixture(scope="module")
def suite_envs():
    """One instance of each suite env at EPISODE steps, shared by every bi-level build of this module."""
    return {name: build_env(name, EPISODE) for name in SUITE}


def traces(bl, actions, beta):
    """Recorded episodes (vmapped over keys and constant actions) of the BiLevel `bl`, compiled once per call."""
    keys = jax.random.split(jax.random.PRNGKey(0), len(actions))
    run = jax.jit(jax.vmap(lambda k, a, b: bl.episode_trace(k, constant_policy, a, b), in_axes=(0, 0, None)))
    return jax.device_get(run(keys, actions, beta))


def beta_for(bl, alpha: float) -> BetaParams:
    if bl.beta is None:
        return bl.no_beta()
    return BetaParams(bl.beta.init_flat(jax.random.PRNGKey(1)), jnp.float32(alpha))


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


# --- the reward: no action term ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(SUITE))
def test_reward_has_no_action_term(name, suite_envs):
    """evoctl's reward is brax's (default weights) minus brax's own reported action penalty, which is not zero for
    these actions; where brax has none (the pendulums), it is brax's reward. Both from the same state and action."""
    ours, spec = suite_envs[name], SUITE[name]
    theirs = brax_envs.get_environment(name, backend="mjx", n_frames=1)
    theirs.sys = ours.sys  # the same model at the same timestep; brax's reward weights are the only difference
    action = jnp.linspace(-0.9, 0.7, ours.action_size)

    @jax.jit
    def both(key):
        s = ours.reset(key)
        return ours.step(s, action), theirs.step(s, action)

    mine, default = both(jax.random.PRNGKey(5))
    if spec.control_metric is None:
        assert float(mine.reward) == float(default.reward)
        return
    penalty = spec.control_weight * float(default.metrics[spec.control_metric])
    assert penalty < -1e-3, "brax's action penalty should be non-zero for this action"
    np.testing.assert_allclose(float(mine.reward), float(default.reward) - penalty, rtol=1e-5, atol=1e-5)
    if spec.reward is None:  # the weight is a constructor argument: brax reports a zero penalty
        assert float(mine.metrics[spec.control_metric]) == 0.0


def test_normalised_action_envs_get_the_ctrl_range(suite_envs):
    """humanoid, humanoidstandup, inverted_pendulum and pusher rescale [-1, 1] to the ctrl range inside brax's
    step: evoctl's units there are [-1, 1] and the gear is scaled to the torque a unit gives."""
    for name, env in suite_envs.items():
        lo, hi = env.mj_model.actuator_ctrlrange.T
        if SUITE[name].normalised_actions:
            assert np.all(env.joints.ctrl_high == 1) and np.all(env.joints.ctrl_low == -1)
            np.testing.assert_allclose(env.joints.gear, env.mj_model.actuator_gear[:, 0] * hi)
        else:
            np.testing.assert_array_equal(env.joints.ctrl_high, hi)
            np.testing.assert_array_equal(env.joints.gear, env.mj_model.actuator_gear[:, 0])
    pusher = suite_envs["pusher"]
    s = jax.jit(lambda k: pusher.step(pusher.reset(k), jnp.ones(7)))(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(s.pipeline_state.ctrl), pusher.mj_model.actuator_ctrlrange[:, 1])


# --- termination ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tipping_pendulum():
    """InvertedPendulum under full force: the pole tips past 0.2 rad in the middle of a G-step window. Returns the
    BiLevel, its recorded episode, and the same episode stepped on the bare env (brax's `done` per step)."""
    steps = 200
    env = build_env("inverted_pendulum", steps)
    bl = build_bilevel(config("inverted_pendulum", "torque_lf", steps=steps), env=env)
    action = jnp.ones((1, 1))
    tr = traces(bl, action, bl.no_beta())
    key = jax.random.split(jax.random.split(jax.random.PRNGKey(0), 1)[0])[0]  # the episode's reset key

    @jax.jit
    def bare(key):
        def step(s, _):
            s = env.step(s, jnp.ones(1))
            return s, (s.reward, s.done)

        return jax.lax.scan(step, env.reset(key), None, length=steps)[1]

    rewards, done = jax.device_get(bare(key))
    return bl, tr, np.asarray(rewards), np.asarray(done)


def test_termination_masks_the_rest_of_the_episode(tipping_pendulum):
    bl, tr, rewards, done = tipping_pendulum
    d = int(np.argmax(done > 0))  # the step at which brax says the pole has tipped over
    assert done[d] > 0 and 0 < d < 150 and d % bl.G not in (0, bl.G - 1), "a termination inside a window"
    active, reward = tr["active"][0], tr["reward"][0]
    assert active[: d + 1].all() and not active[d + 1:].any()
    np.testing.assert_array_equal(reward[: d + 1], rewards[: d + 1])
    assert np.all(reward[d + 1:] == 0) and rewards[d + 1:].sum() > 0  # brax would have gone on paying
    # ES fitness is the episode's return: the rewards up to the termination only.
    ret = jax.jit(lambda k: bl.episode_return(k, constant_policy, jnp.ones(1), bl.no_beta()))(
        jax.random.split(jax.random.PRNGKey(0), 1)[0])
    assert float(ret) == pytest.approx(rewards[: d + 1].sum(), rel=1e-6)


def test_ppo_sees_a_termination_as_terminal_and_earns_nothing_after_it(tipping_pendulum):
    bl, _, rewards, done = tipping_pendulum
    d = int(np.argmax(done > 0))
    hl = HighLevelEnv(bl)
    start = bl.init(jax.random.PRNGKey(99))
    step = jax.jit(lambda s: hl.step(s, jnp.ones(1), bl.no_beta(), start))
    state = hl.reset(jax.random.split(jax.random.PRNGKey(0), 1)[0])
    for h in range(d // bl.G + 1):
        state = step(state)
        assert bool(state.terminated) == (h == d // bl.G) and not bool(state.truncated)
    window = slice((d // bl.G) * bl.G, d + 1)
    assert float(state.reward) == pytest.approx(rewards[window].sum(), rel=1e-6)
    assert float(state.returned_episode_return) == pytest.approx(rewards[: d + 1].sum(), rel=1e-6)
    assert np.array_equal(state.obs, start.env_state.obs) and int(state.carry.t) == 0  # went on from a fresh start


@pytest.mark.slow
@pytest.mark.parametrize("env_name", list(SUITE))
@pytest.mark.parametrize("method,variant", [("evocontrol", v) for v in VARIANTS] +
                         [(m, "full_state") for m in METHODS if m != "evocontrol"])
def test_every_method_on_every_env(env_name, method, variant, suite_envs):
    """The whole matrix (130 compiles: about an hour on 2 CPU cores); CI runs the COMBOS above."""
    env = suite_envs[env_name]
    bl = build_bilevel(config(env_name, method, variant), env=env)
    tr = traces(bl, jnp.stack([jnp.full((env.action_size,), 0.3)]), beta_for(bl, 0.5))
    assert np.all(np.isfinite(tr["reward"])) and np.all(np.abs(tr["u"]) <= np.abs(env.joints.ctrl_high) + 1e-6)
