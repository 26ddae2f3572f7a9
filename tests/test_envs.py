"""The MJX environments: agreement with native MuJoCo, the safety obstacle, observation sizes, `evoctl envs`."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from evoctl.envs.base import load_model


def native_joint_angle(asset: str, state, ctrl: np.ndarray) -> np.ndarray:
    """q0 after each of mujoco.mj_step's steps (float64) from the MJX state's qpos/qvel, under `ctrl`."""
    model = load_model(asset)
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(state.pipeline_state.qpos, dtype=np.float64)
    data.qvel[:] = np.asarray(state.pipeline_state.qvel, dtype=np.float64)
    q = np.empty(len(ctrl))
    for i, u in enumerate(ctrl):
        data.ctrl[0] = u
        mujoco.mj_step(model, data)
        q[i] = data.qpos[0]
    return q


def test_mjx_agrees_with_native_mujoco(reacher):
    """Same XML, same controls: MJX (float32) tracks mujoco.mj_step (float64) within 1e-4 rad over 1000 steps.

    The controls swing the arm across most of its range without slamming into the joint limits: a limit impact
    amplifies float32 rounding (6e-4 rad seen with harder controls; 8e-7 with jax_enable_x64), which is a precision
    effect, not a physics mismatch."""
    steps = 1000
    t = np.arange(steps) * 0.002
    ctrl = (0.3 * np.sin(2 * np.pi * 1.5 * t) + 0.1 * np.sign(np.sin(2 * np.pi * 4.0 * t))).astype(np.float32)

    state = jax.jit(reacher.reset)(jax.random.PRNGKey(7))

    def body(s, u):
        s = reacher.step(s, u[None])
        return s, s.pipeline_state.qpos[0]

    _, q_mjx = jax.jit(lambda s, c: jax.lax.scan(body, s, c))(state, jnp.asarray(ctrl))

    q_native = native_joint_angle("reacher1d.xml", state, ctrl)
    err = np.max(np.abs(np.asarray(q_mjx) - q_native))
    assert np.ptp(q_native) > 1.0, "the control sequence should move the arm a lot"
    assert err < 1e-4, f"max |q_mjx - q_native| = {err:.2e}"


def _bang_bang_rollouts(env, keys):
    """400 steps of torques switching every 16 steps between +-1 and +-0.3: they slam the arm into both limits.
    Returns (initial qpos, qvel, torques), (qpos, qvel) per step, as numpy."""

    def one(key):
        k_reset, k_act = jax.random.split(key)
        torques = jax.random.choice(k_act, jnp.asarray([-1.0, -0.3, 0.3, 1.0]), (25,))

        def step(s, i):
            s = env.step(s, torques[i // 16][None])
            return s, (s.pipeline_state.qpos, s.pipeline_state.qvel)

        s0 = env.reset(k_reset)
        return (s0.pipeline_state.qpos, s0.pipeline_state.qvel, torques), jax.lax.scan(step, s0, jnp.arange(400))[1]

    return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(keys))


def _reacher_with_options(monkeypatch, **options):
    import evoctl.envs.base as base
    from evoctl.envs import Reacher1D

    load = base.load_model

    def patched(asset, brax_custom=True):
        model = load(asset, brax_custom)
        for name, value in options.items():
            setattr(model.opt, name, value)
        return model

    with monkeypatch.context() as m:
        m.setattr(base, "load_model", patched)
        return Reacher1D()


def test_reacher_solver_caps_change_no_bit(reacher, monkeypatch):
    """reacher1d.xml caps MJX's solver at 1 iteration (a batched while loop makes the GPU wait for the host every
    iteration) and its line search at 4 (a fixed-length scan under vmap). Bang-bang torques that slam the arm into
    both joint limits give bitwise the same trajectories as MuJoCo's defaults of 100 and 50."""
    assert (reacher.mj_model.opt.iterations, reacher.mj_model.opt.ls_iterations) == (1, 4)
    uncapped = _reacher_with_options(monkeypatch, iterations=100, ls_iterations=50)
    assert (uncapped.mj_model.opt.iterations, uncapped.mj_model.opt.ls_iterations) == (100, 50)
    keys = jax.random.split(jax.random.PRNGKey(0), 32)
    (_, (q_cap, qd_cap)), (_, (q_default, qd_default)) = _bang_bang_rollouts(reacher, keys), _bang_bang_rollouts(uncapped, keys)
    at_limit = (q_default[..., 0] > 3.1) | (q_default[..., 0] < -3.1)
    assert at_limit.sum() > 100, "the torques should drive the arm into its joint limits"
    assert np.array_equal(q_cap, q_default) and np.array_equal(qd_cap, qd_default)


def test_reacher_sparse_mass_matrix_is_as_close_to_mujoco_as_the_dense_one(reacher, monkeypatch):
    """reacher1d.xml asks for the sparse mass matrix: MJX then factors it with array ops instead of a batched
    Cholesky and two triangular solves per step (cuSOLVER on a GPU). It is a different rounding, not a different
    model: against MuJoCo itself (float64, 100 iterations) it is as close as the dense matrix MJX would pick."""
    assert reacher.mj_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    dense = _reacher_with_options(monkeypatch, jacobian=mujoco.mjtJacobian.mjJAC_AUTO)
    keys = jax.random.split(jax.random.PRNGKey(0), 32)
    ((q0, qd0, torques), (q_sparse, _)), (_, (q_dense, _)) = _bang_bang_rollouts(reacher, keys), _bang_bang_rollouts(dense, keys)
    model = dense.mj_model
    model.opt.iterations, model.opt.ls_iterations = 100, 50
    data, native = mujoco.MjData(model), np.zeros(q_sparse.shape)
    for i in range(len(keys)):
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:] = q0[i], qd0[i]
        for t in range(native.shape[1]):
            data.ctrl[:] = torques[i][t // 16]
            mujoco.mj_step(model, data)
            native[i, t] = data.qpos
    err_sparse, err_dense = np.abs(q_sparse - native), np.abs(q_dense - native)
    assert err_sparse.max() < 1e-3 and err_sparse.mean() <= 1.05 * err_dense.mean()
    assert err_sparse.max() <= 1.05 * err_dense.max()
    assert 0 < np.abs(q_sparse - q_dense).max() < 1e-5


def test_reacher_reset_ranges(reacher):
    keys = jax.random.split(jax.random.PRNGKey(0), 512)
    states = jax.jit(jax.vmap(reacher.reset))(keys)
    q, goal = np.asarray(states.obs[:, 0]), np.asarray(states.info["goal"])
    assert q.min() >= -3.13 and q.max() <= 3.13 and np.ptp(q) > 5.5
    assert goal.min() > -np.pi and goal.max() < np.pi and np.ptp(goal) > 5.5
    np.testing.assert_allclose(np.asarray(states.obs[:, 2:]), 0.11 * np.stack([np.cos(goal), np.sin(goal)], 1), atol=1e-6)


def test_reacher_reward_is_tip_distance(reacher):
    state = jax.jit(reacher.reset)(jax.random.PRNGKey(3))
    goal = float(state.info["goal"])
    state = jax.jit(reacher.step)(state, jnp.zeros(1))
    q1 = float(state.obs[0])
    expected = -((0.11 * np.cos(q1) - 0.11 * np.cos(goal)) ** 2 + (0.11 * np.sin(q1) - 0.11 * np.sin(goal)) ** 2)
    assert float(state.reward) == pytest.approx(expected, abs=1e-6)


def test_tip_radius_scores_the_tip_at_that_radius(reacher):
    """env_options.tip_radius (0.2 m: the paper's Table 24 scale) scores the distance of the tip and the goal on a
    circle of that radius; the observation keeps the fingertip's 0.11 m."""
    from types import SimpleNamespace

    from evoctl.config import EnvOptions
    from evoctl.envs import build_env

    far = build_env("reacher1d", options=EnvOptions(tip_radius=0.2))
    q, goal = 0.7, -2.1
    on_circle = lambda r, a: r * np.array([np.cos(a), np.sin(a)], np.float32)
    xpos = np.zeros((reacher.mj_model.nbody, 3), np.float32)
    xpos[reacher._tip_body, :2] = on_circle(0.11, q)
    ps = SimpleNamespace(xpos=jnp.asarray(xpos), qpos=jnp.asarray([q, *on_circle(0.11, goal)]), qvel=jnp.zeros(3))
    info = {"goal_xy": jnp.asarray(on_circle(0.11, goal))}
    (r_near, obs_near), (r_far, obs_far) = reacher._reward_and_obs(ps, info), far._reward_and_obs(ps, info)
    assert float(r_near) == pytest.approx(-np.sum((on_circle(0.11, q) - on_circle(0.11, goal)) ** 2), rel=1e-5)
    assert float(r_far) == pytest.approx(-np.sum((on_circle(0.2, q) - on_circle(0.2, goal)) ** 2), rel=1e-5)
    np.testing.assert_array_equal(obs_near, obs_far)


def test_fixed_goal_option():
    from evoctl.envs import Reacher1D

    env = Reacher1D(fixed_goal=True)
    s = jax.jit(env.reset)(jax.random.PRNGKey(11))
    assert float(s.obs[0]) == 0.0 and float(s.info["goal"]) == pytest.approx(np.pi / 2)


def test_safety_obstacle_frequency(safety):
    n = 2000
    states = jax.jit(jax.vmap(safety.reset))(jax.random.split(jax.random.PRNGKey(1), n))
    frac = float(np.mean(np.asarray(states.info["obstacle_present"])))
    three_sigma = 3 * np.sqrt(0.25 * 0.75 / n)
    assert abs(frac - 0.25) < three_sigma, frac
    q0 = np.asarray(states.obs[:, 0])
    assert np.all(q0 == 0.0)


def test_safety_contact_force_and_penalty():
    from evoctl.envs import SafetyReacher

    env = SafetyReacher(obstacle_prob=1.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(5))
    assert float(state.obs[4]) == 0.0

    def body(s, _):
        s = env.step(s, jnp.ones(1) * 0.5)  # push towards pi/2, through the obstacle
        return s, (s.obs[4], s.reward, s.obs[0])

    _, (force, reward, q) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=400))(state)
    force, reward, q = map(np.asarray, (force, reward, q))
    touching = force > 0
    assert touching.any(), "the arm never touched the obstacle"
    np.testing.assert_allclose(reward[touching], -np.abs(q[touching] - np.pi / 2) - np.pi, rtol=1e-5)
    np.testing.assert_allclose(reward[~touching], -np.abs(q[~touching] - np.pi / 2), rtol=1e-5)
    assert q.max() < np.pi / 2, "the obstacle should stop the arm short of the goal"


def test_safety_without_obstacle_reaches_goal_freely():
    from evoctl.envs import SafetyReacher

    env = SafetyReacher(obstacle_prob=0.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(5))

    def body(s, _):
        s = env.step(s, jnp.ones(1) * 0.5)
        return s, s.obs[4]

    _, force = jax.jit(lambda s: jax.lax.scan(body, s, None, length=400))(state)
    assert float(np.max(np.asarray(force))) == 0.0


@pytest.mark.parametrize("env_name", ["reacher", "safety"])
def test_declared_observation_size_is_what_reset_and_step_give(env_name, request):
    env = request.getfixturevalue(env_name)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    stepped = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((env.action_size,), jnp.float32))
    assert state.obs.shape == stepped.obs.shape == (env.observation_size,)


def test_envs_cli_json():
    out = subprocess.run([sys.executable, "-m", "evoctl", "envs", "--json"], capture_output=True, text=True, check=True)
    rows = {r["name"]: r for r in json.loads(out.stdout.strip().splitlines()[-1])}
    assert rows["reacher1d"]["observation_size"] == 4 and rows["reacher1d"]["action_size"] == 1
    assert rows["safety_reacher"]["observation_size"] == 5
    assert rows["reacher1d"]["dt"] == pytest.approx(0.002) and rows["reacher1d"]["episode_steps"] == 1000
    from evoctl.config import ENVS

    assert list(rows) == list(ENVS)  # every env, the Brax suite's too
    assert (rows["ant"]["observation_size"], rows["ant"]["action_size"], rows["ant"]["joints"]) == (27, 8, 8)
    assert (rows["humanoid"]["observation_size"], rows["humanoid"]["joints"]) == (244, 17)
    assert all(r["dt"] == pytest.approx(0.002) and r["episode_steps"] == 1000 for r in rows.values())


def test_safety_reacher_limit_impact_agrees_with_native_mujoco():
    """The obstacle's 1e10 armature once stalled MJX's solver (its convergence test scales by the mass matrix's
    trace): after slamming into the -pi/2 joint limit, MJX let the arm through by 0.04 rad. The MJCF's solver
    tolerance fixes that; this drives the arm into the limit and back and compares with mujoco.mj_step."""
    from evoctl.envs import SafetyReacher

    env = SafetyReacher(obstacle_prob=0.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    ctrl = np.concatenate([-np.ones(200), np.ones(300)]).astype(np.float32)

    def body(s, u):
        s = env.step(s, u[None])
        return s, s.pipeline_state.qpos[0]

    _, q_mjx = jax.jit(lambda s, c: jax.lax.scan(body, s, c))(state, jnp.asarray(ctrl))
    q_native = native_joint_angle("safety_reacher.xml", state, ctrl)
    assert q_native.min() < -1.6, "the arm should reach the joint limit"
    assert np.max(np.abs(np.asarray(q_mjx) - q_native)) < 1e-3


def test_environments_build_without_compiling_copies(reacher):
    """brax's model loader ends by copying every leaf with jnp.array, one compiled `copy` program per distinct shape;
    evoctl's loader gives the same system (structure, values, dtypes, weak types) without those copies. Both share
    MJX's own compiles (`put_model`'s staging). JAX's in-memory caches are cleared before each loader, so programs
    an earlier test in this process compiled are counted again rather than hidden."""
    import logging

    from brax.io import mjcf

    from evoctl.envs.base import brax_system, load_model

    class Count(logging.Handler):
        def __init__(self):
            super().__init__()
            self.names = []

        def emit(self, record):
            if record.getMessage().startswith("Compiling"):
                self.names.append(record.getMessage().split(" with")[0].removeprefix("Compiling "))

    def compiled_by(load):
        jax.clear_caches()
        handler, logger = Count(), logging.getLogger("jax")
        logger.addHandler(handler)
        try:
            with jax.log_compiles(True):
                system = load(model)
        finally:
            logger.removeHandler(handler)
        return system, handler.names

    model = load_model(reacher.asset, brax_custom=False)
    ours, ours_compiled = compiled_by(brax_system)
    theirs, theirs_compiled = compiled_by(mjcf.load_model)
    copies = [name for name in theirs_compiled if name == "jit(copy)"]
    assert len(copies) > 10, theirs_compiled  # brax's copies are there to be avoided (else this checks nothing)
    assert "jit(copy)" not in ours_compiled, ours_compiled
    assert sorted(ours_compiled) == sorted(n for n in theirs_compiled if n != "jit(copy)")  # MJX's, shared
    a, b = jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs)
    assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(theirs)
    for x, y in zip(a, b):
        assert (x.dtype, x.weak_type, x.shape) == (y.dtype, y.weak_type, y.shape)
        assert np.array_equal(np.asarray(x), np.asarray(y))
