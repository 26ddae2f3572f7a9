"""The Brax suite's rewards and terminations: no action term in any reward, the ctrl range of the normalised-action
envs, and a termination that ends the episode for ES fitness and for PPO, inside a G-step window too."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from conftest import constant_policy
from suite_helpers import EPISODE, config, traces

from evoctl.control.bilevel import HighLevelEnv
from evoctl.control.methods import build_bilevel
from evoctl.envs import SUITE, build_env
from evoctl.envs.brax_suite import mujoco_warnings_as_python_warnings


@pytest.fixture(scope="module")
def suite_envs():
    return {name: build_env(name, EPISODE) for name in SUITE}


# --- the reward: no action term ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(SUITE))
def test_reward_has_no_action_term(name, suite_envs):
    """evoctl's reward is brax's (default weights) minus brax's own reported action penalty, which is not zero for
    these actions; where brax has none (the pendulums), it is brax's reward. Both from the same state and action,
    and the same physics step: brax's env is handed evoctl's stepped state (one MJX step compiles, not two)."""
    ours, spec = suite_envs[name], SUITE[name]
    with mujoco_warnings_as_python_warnings():  # brax's halfcheetah.xml: MuJoCo's deprecation, not a log file
        theirs = brax_envs.get_environment(name, backend="mjx", n_frames=1)
    theirs.sys = ours.sys  # the same model at the same timestep; brax's reward weights are the only difference
    action = jnp.linspace(-0.9, 0.7, ours.action_size)

    @jax.jit
    def both(key):
        s = ours.reset(key)
        mine = ours.step(s, action)
        theirs.pipeline_step = lambda pipeline_state, act: mine.pipeline_state
        return mine, theirs.step(s, action)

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
    # Compiled, not run eagerly: an MJX reset run op by op compiles each of its hundreds of ops on its own.
    start = jax.jit(bl.init)(jax.random.PRNGKey(99))
    step = jax.jit(lambda s: hl.step(s, jnp.ones(1), bl.no_beta(), start))
    state = jax.jit(hl.reset)(jax.random.split(jax.random.PRNGKey(0), 1)[0])
    for h in range(d // bl.G + 1):
        state = step(state)
        assert bool(state.terminated) == (h == d // bl.G) and not bool(state.truncated)
    window = slice((d // bl.G) * bl.G, d + 1)
    assert float(state.reward) == pytest.approx(rewards[window].sum(), rel=1e-6)
    assert float(state.returned_episode_return) == pytest.approx(rewards[: d + 1].sum(), rel=1e-6)
    assert np.array_equal(state.obs, start.env_state.obs) and int(state.carry.t) == 0  # went on from a fresh start
