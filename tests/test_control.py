"""The low-level controllers: PD laws and the Kd rule, beta_NN's Table 2 observations, the alpha blend, the bi-level
rollout's batching and episode masking.

Compile time dominates on CPU, so every rollout is compiled once per module and reused: the PD gains travel as
traced arguments (the BiLevel is rebuilt inside the jitted function with `dataclasses.replace`), and the policy is
`constant_policy`, whose parameters are the action, so one compiled rollout serves many gains and targets.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import constant_policy

from evoctl.config import from_dict
from evoctl.control import lowlevel, pd
from evoctl.control.bilevel import BetaParams
from evoctl.control.methods import build_bilevel
from evoctl.envs import Reacher1D

HALF = 3.13  # reacher1d's joint range is +-3.13: the position law decodes a -> 0 + a * 3.13
TARGET = 1.0  # rad, the fixed target of the PD position rollouts
N_KEYS = 20
HIDDEN = 64  # beta_NN width for these tests (the blend logic does not depend on it; 256 only costs time)


def _with_gains(bl, kp, kd):
    return dataclasses.replace(bl, gains=pd.Gains(kp, kd))


def _action(angle: float) -> jax.Array:
    return jnp.asarray([angle / HALF], jnp.float32)


# --- module-scoped builds: each compiled rollout shape exists once ---------------------------------------------
@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.PRNGKey(0), N_KEYS)


@pytest.fixture(scope="module")
def pd_bl(reacher):
    return build_bilevel(from_dict({"method": "pd_position"}), env=reacher)


@pytest.fixture(scope="module")
def beta_bls(reacher):
    """evocontrol BiLevels for the variants the blend tests use, built by build_bilevel (its wiring included)."""
    out = {}
    for variant in ("full_state", "learned_gains"):
        cfg = from_dict({"method": "evocontrol", "variant": variant, "es": {"hidden": HIDDEN}})
        bl = build_bilevel(cfg, env=reacher)
        assert bl.beta.variant == variant and bl.beta.hidden == HIDDEN and bl.beta.obs_size == 4
        assert bl.beta.joints is reacher.joints and bl.G == 16 and bl.episode_steps == 1000
        out[variant] = bl
    return out


@pytest.fixture(scope="module")
def pd_traces(pd_bl):
    """jit(vmap over env keys) of a pure PD position episode_trace; gains and action are arguments."""

    def run(kp, kd, key, action):
        bl = _with_gains(pd_bl, kp, kd)
        return bl.episode_trace(key, constant_policy, action, bl.no_beta())

    return jax.jit(jax.vmap(run, in_axes=(None, None, 0, None)))


@pytest.fixture(scope="module")
def pd_result(pd_bl, pd_traces, keys):
    """The reference PD rollout: 20 random starts, target 1.0 rad, default gains."""
    return jax.device_get(pd_traces(pd_bl.gains.kp, pd_bl.gains.kd, keys, _action(TARGET)))


@pytest.fixture(scope="module")
def beta_traces(beta_bls):
    """Per variant: jit(vmap over env keys) of a blended episode_trace; gains, action, flat, alpha are arguments."""

    def make(template):
        def run(kp, kd, key, action, flat, alpha):
            bl = _with_gains(template, kp, kd)
            return bl.episode_trace(key, constant_policy, action, BetaParams(flat, alpha))

        return jax.jit(jax.vmap(run, in_axes=(None, None, 0, None, None, None)))

    return {variant: make(bl) for variant, bl in beta_bls.items()}


@pytest.fixture(scope="module")
def fixed_env():
    return Reacher1D(fixed_goal=True)  # starts at q = 0, qdot = 0


# --- 1. PD position reaches a fixed target ---------------------------------------------------------------------
def test_pd_position_reaches_fixed_target_from_random_starts(pd_result):
    q = pd_result["q"][:, :, 0]
    assert q.shape == (N_KEYS, 1000)
    assert np.ptp(q[:, 0]) > 4.0, "the starts should cover most of the joint range"
    assert (np.abs(q[:, 0] - TARGET) > 0.5).sum() >= 15, "most starts should be far from the target"
    np.testing.assert_allclose(pd_result["target"][:, 0, 0], TARGET, atol=1e-6)
    final_err = np.abs(q[:, -1] - TARGET)
    assert final_err.max() < 0.05, f"final |q - 1.0| per start: {np.round(final_err, 4)}"
    # and it stays there (not just passing through at the last step)
    assert np.abs(q[:, -100:] - TARGET).max() < 0.05


# --- 2. the Kd rule: critical damping -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def step_response(fixed_env):
    """jit(vmap over gain sets) of a PD position episode from rest at q = 0."""
    cfg = from_dict({"method": "pd_position", "env_options": {"fixed_goal": True}})
    bl = build_bilevel(cfg, env=fixed_env)

    def run(kp, kd, action):
        b = _with_gains(bl, kp, kd)
        return b.episode_trace(jax.random.PRNGKey(0), constant_policy, action, b.no_beta())

    return bl, jax.jit(jax.vmap(run, in_axes=(0, 0, None)))


def test_kd_rule_gives_critically_damped_step_response(step_response, fixed_env):
    bl, run = step_response
    step = 0.3  # rad: Kp * e = 0.3 < 1, so the command never saturates and the loop is linear
    zetas = (1.0, 0.2)
    gains = [pd.make_gains(fixed_env.joints, 1.0, damping_ratio=z) for z in zetas]
    kp = jnp.stack([g.kp for g in gains])
    kd = jnp.stack([g.kd for g in gains])
    tr = jax.device_get(run(kp, kd, _action(step)))
    q, u = tr["q"][:, :, 0], tr["u"][:, :, 0]
    target = float(tr["target"][0, 0, 0])
    assert target == pytest.approx(step, abs=1e-6)
    assert np.all(q[:, 0] == 0.0), "fixed_goal starts at q = 0"
    assert np.abs(u).max() < 0.99, "the step must stay inside the ctrl range (no saturation)"

    overshoot = (q.max(axis=1) - target) / target
    crit, under = overshoot
    assert crit < 0.02, f"zeta = 1 overshoots by {crit:.2%}"
    assert under > 0.10, f"zeta = 0.2 should overshoot clearly, got {under:.2%}"
    # critical damping is also fast: it settles on the target (not sluggish, as an overdamped Kd would be)
    assert abs(q[0, -1] - target) < 0.01 * step
    t90 = int(np.argmax(q[0] >= 0.9 * target))
    assert 0 < t90 < 200, f"zeta = 1 reached 90% of the step after {t90} steps (critical: ~140)"


@pytest.mark.parametrize("env_name", ["reacher", "safety"])
def test_derive_kd_matches_closed_form(env_name, request):
    env = request.getfixturevalue(env_name)
    model = env.mj_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full_m = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full_m)
    dof = model.jnt_dofadr[model.actuator_trnid[:, 0]]
    inertia = np.diag(full_m)[dof]
    gear = model.actuator_gear[:, 0]
    assert np.all(inertia >= model.dof_armature[dof]) and np.all(inertia > 1.0), "armature must be included"
    np.testing.assert_allclose(env.joints.inertia, inertia, rtol=1e-12)
    for kp in (1.0, 5.0):
        for zeta in (1.0, 0.2, 0.7):
            expected = 2.0 * zeta * np.sqrt(gear * kp * inertia) / gear
            got = pd.derive_kd(env.joints, np.full(env.joints.n, kp), zeta)
            np.testing.assert_allclose(got, expected, rtol=1e-12)
            g = pd.make_gains(env.joints, kp, damping_ratio=zeta)
            np.testing.assert_allclose(g.kd, expected, rtol=1e-6)
            np.testing.assert_allclose(g.kp, kp)
    assert pd.make_gains(env.joints, 1.0, kd=0.3).kd[0] == np.float32(0.3)  # an explicit Kd wins
    with pytest.raises(ValueError):
        pd.make_gains(env.joints, -1.0, kd=0.1)
    with pytest.raises(ValueError):
        pd.make_gains(env.joints, 1.0, kd=-0.1)


def test_table5_sweep_varies_kp_alone_under_the_papers_definition(reacher):
    """Table 5 keeps the Kd tuned at Kp = 1 (control.kd_at_kp = 1) while Kp varies; without it Kd follows sqrt(Kp)."""
    kps = (0.001, 0.1, 1.0, 10.0)
    tuned = pd.make_gains(reacher.joints, 1.0).kd
    for kp in kps:
        g = pd.make_gains(reacher.joints, kp, kd_at_kp=1.0)
        assert g.kp[0] == np.float32(kp) and np.array_equal(g.kd, tuned)
        np.testing.assert_allclose(pd.make_gains(reacher.joints, kp).kd, tuned * np.sqrt(kp), rtol=1e-6)
    cfg = from_dict({"control": {"kp": 0.1, "kd_at_kp": 1.0}})
    assert np.array_equal(build_bilevel(cfg).gains.kd, tuned)


# --- 3. the alpha blend ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["full_state", "learned_gains"])
def test_alpha_one_reproduces_pure_pd_bitwise(variant, beta_bls, beta_traces, pd_bl, pd_result, keys):
    bl = beta_bls[variant]
    assert bl.law == "position" and bl.beta.variant == variant
    flat = bl.beta.init_flat(jax.random.PRNGKey(42))
    kp, kd = pd_bl.gains
    np.testing.assert_array_equal(bl.gains.kp, kp)
    np.testing.assert_array_equal(bl.gains.kd, kd)
    run = beta_traces[variant]
    blended = jax.device_get(run(kp, kd, keys, _action(TARGET), flat, jnp.float32(1.0)))
    for name in ("q", "qd", "u", "reward"):
        assert np.array_equal(blended[name], pd_result[name]), f"alpha = 1 changed {name!r}"
    assert np.array_equal(blended["reward"].sum(axis=1), pd_result["reward"].sum(axis=1))
    # the network is not a no-op: at alpha = 0.5 the same rollout differs from pure PD
    half = jax.device_get(run(kp, kd, keys, _action(TARGET), flat, jnp.float32(0.5)))
    assert not np.array_equal(half["u"], pd_result["u"])


@pytest.mark.parametrize("variant", ["full_state", "learned_gains"])
def test_alpha_zero_ignores_pd_gains(variant, beta_bls, beta_traces, keys):
    bl1 = beta_bls[variant]
    bl5 = dataclasses.replace(bl1, gains=pd.make_gains(bl1.env.joints, 5.0))
    assert dataclasses.replace(bl5, gains=bl1.gains) == bl1, "the two BiLevels differ only in their gains"
    assert not np.array_equal(bl1.gains.kp, bl5.gains.kp)
    flat = bl1.beta.init_flat(jax.random.PRNGKey(7))
    run = beta_traces[variant]

    def rollout(bl, alpha):
        return jax.device_get(run(bl.gains.kp, bl.gains.kd, keys, _action(TARGET), flat, jnp.float32(alpha)))

    a1, a5 = rollout(bl1, 0.0), rollout(bl5, 0.0)
    for name in ("q", "u", "reward"):
        assert np.array_equal(a1[name], a5[name]), f"alpha = 0: PD gains leaked into {name!r}"
    h1, h5 = rollout(bl1, 0.5), rollout(bl5, 0.5)
    assert not np.array_equal(h1["u"], h5["u"]) and not np.array_equal(h1["q"], h5["q"])


# --- 4. Table 2 observation and output sizes ------------------------------------------------------------------
# per variant: (observation length for reacher1d (obs 4, n = 1), output size for n = 1)
EXPECTED_SIZES = {
    "full_state": (9, 1),  # s a e q qd phase
    "residual_state": (2, 1),  # e phase
    "target_proprio": (5, 1),  # a q qd e phase
    "target": (4, 1),  # a q qd phase
    "learned_gains": (8, 2),  # s a q qd phase -> (Kp, Kd)
    "delta_position": (9, 1),  # s a e q qd phase
}


@pytest.fixture(scope="module")
def env_obs_sizes(reacher, safety):
    """Observation sizes from an abstract reset (brax's `observation_size` runs a slow eager reset)."""
    key = jax.random.PRNGKey(0)
    return {name: jax.eval_shape(env.reset, key).obs.shape[0] for name, env in (("reacher1d", reacher), ("safety_reacher", safety))}


@pytest.mark.parametrize("env_name,obs_size", [("reacher", 4), ("safety", 5)])
def test_table2_observation_and_output_sizes(env_name, obs_size, env_obs_sizes, request):
    env = request.getfixturevalue(env_name)
    assert env_obs_sizes[env.name] == obs_size
    n = env.joints.n
    assert n == 1
    assert set(lowlevel.VARIANTS) == set(EXPECTED_SIZES)
    q = jnp.full((n,), 0.3)
    qd = jnp.full((n,), -0.2)
    s = jnp.arange(obs_size, dtype=jnp.float32)
    for i, variant in enumerate(lowlevel.VARIANTS):
        net = lowlevel.BetaNet(variant, obs_size, env.joints, hidden=16)
        mem = pd.init_memory(q)
        target = pd.decode(net.base_law, jnp.full((n,), 0.5), env.joints, 3.14, mem)
        e, edot = pd.errors(net.base_law, target, mem, q, qd)
        obs = lowlevel.observation(variant, s, target, e, q, qd, 3 / 16)
        uses_s = "s" in lowlevel.VARIANTS[variant][0]
        expected_len = EXPECTED_SIZES[variant][0] + (obs_size - 4) * uses_s
        assert obs.shape == (expected_len,), variant
        assert lowlevel.observation_size(variant, obs_size, n) == expected_len == net.input_size, variant
        # shapes only, abstractly: eager flax init/apply would compile every op of every variant
        flat = jax.eval_shape(net.init_flat, jax.random.PRNGKey(i))
        assert flat.shape == (net.num_params,) and flat.dtype == jnp.float32
        out = jax.eval_shape(lambda f, o: net.raw(net.unravel(f), o), flat, obs)
        n_out = EXPECTED_SIZES[variant][1] * n
        assert out.shape == (n_out,), variant
        assert net.output_kind == ("gains" if variant == "learned_gains" else "torque")
        assert jax.eval_shape(lambda f: net.command(net.unravel(f), obs, e, edot), flat).shape == (n,), variant
        assert net.base_law == ("delta" if variant == "delta_position" else "position")


# --- 5. population x environments in one jitted call ----------------------------------------------------------
@pytest.fixture(scope="module")
def population_returns(beta_bls):
    template = beta_bls["full_state"]

    def one(kp, kd, key, action, flat, alpha):
        bl = _with_gains(template, kp, kd)
        return bl.episode_return(key, constant_policy, action, BetaParams(flat, alpha))

    over_envs = jax.vmap(one, in_axes=(None, None, 0, None, None, None))
    over_members = jax.vmap(over_envs, in_axes=(None, None, None, None, 0, 0))
    return jax.jit(over_members)


def test_population_by_env_batch_in_one_call(population_returns, beta_bls, pd_result, keys):
    bl = beta_bls["full_state"]
    member_keys = jax.random.split(jax.random.PRNGKey(3), 4)
    flats = jnp.stack([bl.beta.init_flat(k) for k in member_keys])
    alphas = jnp.asarray([1.0, 0.5, 0.5, 0.0], jnp.float32)
    env_keys = keys[:3]
    returns = np.asarray(population_returns(bl.gains.kp, bl.gains.kd, env_keys, _action(TARGET), flats, alphas))
    assert returns.shape == (4, 3)
    assert np.all(np.isfinite(returns))
    for i in range(4):
        for j in range(i + 1, 4):
            assert not np.allclose(returns[i], returns[j]), f"members {i} and {j} gave the same returns"
    # member 0 (alpha = 1) is pure PD: its return is the sum of exactly the 1000 low-level rewards of the trace
    np.testing.assert_allclose(returns[0], pd_result["reward"][:3].sum(axis=1), rtol=1e-5)


# --- 6. learned gains stay positive ---------------------------------------------------------------------------
def test_learned_gains_are_positive_on_extreme_outputs(reacher):
    net = lowlevel.BetaNet("learned_gains", 4, reacher.joints, hidden=16)
    for raw in (-1e4, -100.0, 0.0, 100.0, 1e4):
        kp, kd = net.gains(jnp.full((2 * net.joints.n,), raw, jnp.float32))
        for g in (kp, kd):
            g = np.asarray(g)
            assert g.shape == (1,)
            assert np.all(np.isfinite(g)) and np.all(g > 0), f"raw {raw} -> gain {g}"
            assert np.all(g >= lowlevel.GAIN_FLOOR * (1 - 1e-6))
    kp0, _ = net.gains(jnp.zeros(2))
    assert float(kp0[0]) == pytest.approx(np.log(2.0) + lowlevel.GAIN_FLOOR, rel=1e-6)


def test_learned_gains_large_params_keep_commands_in_ctrl_range(beta_bls, beta_traces, keys):
    bl = beta_bls["learned_gains"]
    net = bl.beta
    flat = 50.0 * net.init_flat(jax.random.PRNGKey(11))
    # the scaled network really produces extreme gains
    obs = jnp.asarray([1.0, -2.0, 0.1, 0.0, 0.3, 1.0, -2.0, 0.5])
    kp, kd = net.gains(net.raw(net.unravel(flat), obs))
    assert np.all(np.isfinite(np.asarray(kp))) and np.all(np.asarray(kp) > 0) and np.all(np.asarray(kd) > 0)
    for e, edot in ((1e3, 1e3), (-1e3, -1e3), (0.0, 0.0)):
        u = net.command(net.unravel(flat), obs, jnp.asarray([e]), jnp.asarray([edot]))
        assert np.all(np.isfinite(np.asarray(u))) and np.all(np.abs(np.asarray(u)) <= 1.0)
    # and through a whole rollout driven by beta_NN alone
    tr = jax.device_get(beta_traces["learned_gains"](bl.gains.kp, bl.gains.kd, keys, _action(TARGET), flat, jnp.float32(0.0)))
    lo, hi = bl.env.joints.ctrl_low, bl.env.joints.ctrl_high
    u, q = tr["u"], tr["q"]
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(q)) and np.all(np.isfinite(tr["reward"]))
    assert np.all(u >= lo) and np.all(u <= hi)
    assert np.ptp(u) > 0.1, "the rollout should actually exercise the controller"


# --- 7. velocity laws -----------------------------------------------------------------------------------------
def test_int_velocity_trapezoidal_integration(reacher):
    joints, dt = reacher.joints, 0.002
    q0 = jnp.asarray([0.2], jnp.float32)
    v = jnp.asarray([1.5], jnp.float32)
    mem = pd.init_memory(q0)
    assert float(mem.q_int[0]) == pytest.approx(0.2) and float(mem.v_prev[0]) == 0.0
    mem1 = pd.advance("int_velocity", mem, v, dt, joints)
    assert float(mem1.q_int[0]) == pytest.approx(0.2 + dt * (0.0 + 1.5) / 2, abs=1e-7)  # first step: (0 + v) / 2
    assert float(mem1.v_prev[0]) == 1.5
    m = mem1
    for k in range(2, 11):
        prev = float(m.q_int[0])
        m = pd.advance("int_velocity", m, v, dt, joints)
        assert float(m.q_int[0]) - prev == pytest.approx(1.5 * dt, rel=1e-4)
    assert float(m.q_int[0]) == pytest.approx(0.2 + 1.5 * dt * (10 - 0.5), abs=1e-6)
    # a change of command is averaged over the step
    w = jnp.asarray([-0.5], jnp.float32)
    m2 = pd.advance("int_velocity", m, w, dt, joints)
    assert float(m2.q_int[0]) - float(m.q_int[0]) == pytest.approx(dt * (1.5 - 0.5) / 2, rel=1e-3)
    # no wind-up past the joint range
    edge = pd.init_memory(jnp.asarray([3.129], jnp.float32))
    for _ in range(5):
        edge = pd.advance("int_velocity", edge, jnp.asarray([3.0]), dt, joints)
    assert float(edge.q_int[0]) == pytest.approx(3.13)
    # the other laws keep no integrator
    for law in ("position", "delta", "velocity", "torque"):
        assert pd.advance(law, mem, v, dt, joints) is mem
    # and int_velocity tracks the integrated target, not the raw command
    e, edot = pd.errors("int_velocity", v, m, jnp.asarray([0.25]), jnp.asarray([0.1]))
    assert float(e[0]) == pytest.approx(float(m.q_int[0]) - 0.25) and float(edot[0]) == pytest.approx(-0.1)


@pytest.fixture(scope="module")
def velocity_steps(fixed_env):
    """jit: reset the fixed-goal reacher, set the step counter to t0, run 4 PD-velocity high-level steps."""
    cfg = from_dict({"method": "pd_velocity", "env_options": {"fixed_goal": True}})
    bl = build_bilevel(cfg, env=fixed_env)

    def run(action, t0, hold=True):
        carry = bl.init(jax.random.PRNGKey(0))
        carry = carry.replace(t=jnp.asarray(t0, jnp.int32))

        def body(c, _):
            c, r, tr = bl.high_level_step(c, action, bl.no_beta(), record=True, hold=hold)
            return c, (r, tr)

        carry, (rewards, trace) = jax.lax.scan(body, carry, None, length=4)
        return carry.t, rewards, trace

    return bl, jax.jit(run, static_argnames="hold")


def test_pd_velocity_tracks_commanded_velocity(velocity_steps):
    bl, run = velocity_steps
    assert bl.law == "velocity"
    a = 0.5
    v = a * bl.max_velocity
    t, _, tr = jax.device_get(run(jnp.asarray([a], jnp.float32), 0))
    qd = tr["qd"].reshape(-1)
    q = tr["q"].reshape(-1)
    np.testing.assert_allclose(tr["target"].reshape(-1), v, rtol=1e-6)
    assert int(t) == 64 and qd[0] == 0.0
    assert abs(qd[-1] - v) < 0.2 * v, f"qdot {qd[-1]:.3f} should approach the command {v:.3f}"
    # steady state of I qdd = g (Kp (v - qd) - Kd qd) - b qd, the law as documented (Kd damps qdot itself)
    j = bl.env.joints
    g, kp, kd, b = j.gear[0], bl.gains.kp[0], bl.gains.kd[0], j.damping[0]
    qd_ss = g * kp * v / (g * (kp + kd) + b)
    assert qd[-16:].mean() == pytest.approx(qd_ss, rel=0.03)
    assert q[-1] > q[0] + 0.5 * v * 64 * bl.dt, "the joint should actually move at about the commanded speed"


# --- 8. episode length: 1000 low-level steps = 62 full high-level steps + one of 8 -----------------------------
def test_episode_of_1000_steps_at_g16(pd_bl, pd_result):
    assert pd_bl.G == 16 and pd_bl.episode_steps == 1000
    assert pd_bl.horizon == 63
    active = pd_result["active"]
    assert active.shape == (N_KEYS, 1000) and active.all()
    assert pd_result["high_level_action"].shape == (N_KEYS, 63, 1)


def test_last_high_level_step_runs_only_the_remaining_steps(velocity_steps):
    bl, run = velocity_steps
    assert bl.episode_steps == 1000 and bl.G == 16
    t, rewards, tr = jax.device_get(run(jnp.asarray([0.5], jnp.float32), 1000 - 8))
    active = tr["active"]  # (4 high-level steps, 16)
    assert int(t) == 1000
    assert active[0].tolist() == [True] * 8 + [False] * 8
    assert not active[1:].any()
    r = tr["reward"]
    assert np.all(r[0, 8:] == 0) and np.all(r[1:] == 0) and np.all(r[0, :8] != 0)
    assert rewards[0] == pytest.approx(r[0, :8].sum(), rel=1e-6) and np.all(rewards[1:] == 0)
    # past the end the physics state is held: q and qdot stop changing after the 8th step
    q = tr["q"].reshape(-1)
    qd = tr["qd"].reshape(-1)
    assert np.all(q[8:] == q[8]) and np.all(qd[8:] == qd[8])
    assert q[8] != q[0], "the 8 active steps moved the arm"


def test_rewards_past_the_end_are_zero_without_holding_the_state(velocity_steps):
    """Whole-episode returns run without `hold` (no copy of the physics state every step): the arm then keeps
    moving past the end, but those steps still earn nothing, so the rewards are the held run's, bit for bit."""
    bl, run = velocity_steps
    action = jnp.asarray([0.5], jnp.float32)
    _, held_rewards, held = jax.device_get(run(action, 1000 - 8, hold=True))
    _, free_rewards, free = jax.device_get(run(action, 1000 - 8, hold=False))
    q_held, q_free = held["q"].reshape(-1), free["q"].reshape(-1)
    assert np.array_equal(q_free[:9], q_held[:9]) and q_free[-1] != q_held[-1], "unheld, the arm moves on"
    assert np.array_equal(free_rewards, held_rewards) and np.all(free["reward"].reshape(-1)[8:] == 0)
