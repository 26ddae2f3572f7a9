"""The Brax suite against native MuJoCo: MJX (through `BraxSuiteEnv.step`) tracks `mujoco.mj_step` on `env.mj_model`
under the same closed-loop PD law, and the Kd rule critically damps each of Ant's joints.

Ant is deliberately not in the MJX comparison: with brax's solver caps for it (1 Newton iteration, 4 line-search
steps) MJX and MuJoCo disagree by ~1e-2 rad over 1000 steps even with jax_enable_x64 (float64 on both sides), and
agree to 1e-15 with the same model at 1 iteration and >= 8 line-search steps, or at 4 iterations and 4 steps. The
options are mirrored (`mirror_options`); the two implementations' line searches differ (MJX's zoom search evaluates
three points a step, MuJoCo's one) and so stop at different step sizes when capped at 4 before converging. A real
difference between the simulators at Ant's settings, not float32 rounding.
"""

from __future__ import annotations

import copy
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from evoctl.config import EnvOptions
from evoctl.control import pd
from evoctl.envs import build_env

STEPS = 1000  # 2 s at 500 Hz


def _ctrl_scale(env) -> np.ndarray:
    """brax's rule from env.step's action to MuJoCo's ctrl: x ctrl_high for a normalised env (symmetric ranges),
    else the identity."""
    if env.spec.normalised_actions:
        return env.mj_model.actuator_ctrlrange[:, 1].copy()
    return np.ones(env.joints.n)


def _pd_targets(joints, amp: float, freq: float) -> np.ndarray:
    """(STEPS, n) slowly moving position targets inside each joint's range: mid + amp * half * sin(...), a
    different phase per joint."""
    t = np.arange(STEPS) * 0.002
    mid = (joints.pos_high + joints.pos_low) / 2
    half = (joints.pos_high - joints.pos_low) / 2
    phase = 1.3 * np.arange(joints.n)
    return (mid + amp * half * np.sin(2 * np.pi * freq * t[:, None] + phase)).astype(np.float32)


# env, Kp, target amplitude (fraction of the half range), target frequency (Hz), bound on max |q_mjx - q_native|
# over all of qpos, least travel (ptp of each actuated joint, rad), whether contacts must occur.
SUITE_CASES = [
    pytest.param("halfcheetah", 5.0, 0.8, 1.0, 6e-5, 0.4, True, id="halfcheetah"),
    pytest.param("reacher", 1.0, 0.5, 0.5, 2e-6, 2.0, False, id="reacher"),
]


@pytest.mark.parametrize("name,kp,amp,freq,tol,min_travel,contacts", SUITE_CASES)
def test_mjx_agrees_with_native_mujoco_on_suite_envs(name, kp, amp, freq, tol, min_travel, contacts):
    """1000 steps of the PD position law u = clip(Kp (q_d - q) - Kd qdot) (Kd from the rule, zeta = 1), each
    simulator fed u from its own state: MJX float32 through env.step in a jitted lax.scan, MuJoCo float64 through
    mj_step on env.mj_model from the MJX reset state, with ctrl = u converted by brax's rule. A closed loop makes
    the joints' errors contract instead of growing chaotically through contacts, so the comparison is tight.

    Measured max |q_mjx - q_native| over all of qpos, reset keys 0-4 (the test runs key 3): halfcheetah (Kp 5,
    joints travelling 0.5-1.2 rad, 9% of commands saturated, 0-4 ground contacts, mean 1.3) up to 6.4e-6 rad on
    the joints and 2e-5 on the root (rootx, m: it integrates the velocity error); reacher (Kp 1, both joints
    swinging 2.7-3 rad) 7.8e-7. Bounds 6e-5 and 2e-6, 2.5-3x the worst seen: float32 rounding, orders below a
    modelling mismatch (Ant at brax's solver caps: 1e-2, see the module docstring). On 2 idle CPU cores the
    jitted scan compiles in ~16 s (halfcheetah) and ~8 s (reacher); the native loop takes 0.02 s."""
    env = build_env(name)
    j, model = env.joints, env.mj_model
    gains = pd.make_gains(j, kp)
    targets = _pd_targets(j, amp, freq)
    scale = _ctrl_scale(env)
    lo, hi = j.ctrl_low, j.ctrl_high

    def law(q, qd, target, xp):
        return xp.clip(gains.kp * (target - q) - gains.kd * qd, lo, hi)

    def body(s, target):
        ps = s.pipeline_state
        u = law(ps.qpos[j.qpos_idx], ps.qvel[j.qvel_idx], target, jnp)
        s = env.step(s, u)
        return s, (s.pipeline_state.qpos, s.pipeline_state.ctrl, u)

    state = jax.jit(env.reset)(jax.random.PRNGKey(3))  # compiled: an eager MJX reset compiles each op on its own
    t0 = time.perf_counter()
    _, (q_mjx, ctrl_mjx, u_mjx) = jax.device_get(jax.jit(lambda s, c: jax.lax.scan(body, s, c))(state, targets))
    mjx_s = time.perf_counter() - t0

    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(state.pipeline_state.qpos, dtype=np.float64)
    data.qvel[:] = np.asarray(state.pipeline_state.qvel, dtype=np.float64)
    q_native, u_native, ncon = np.empty((STEPS, model.nq)), np.empty((STEPS, j.n)), np.empty(STEPS, int)
    for i in range(STEPS):
        u_native[i] = law(data.qpos[j.qpos_idx], data.qvel[j.qvel_idx], targets[i].astype(np.float64), np)
        data.ctrl[:] = u_native[i] * scale
        mujoco.mj_step(model, data)
        q_native[i], ncon[i] = data.qpos, data.ncon

    # brax fed MuJoCo's ctrl by the rule the native loop uses
    np.testing.assert_allclose(ctrl_mjx, u_mjx * scale, rtol=1e-6, atol=0)
    travel = np.ptp(q_native[:, j.qpos_idx], axis=0)
    assert np.all(travel > min_travel), f"every actuated joint should move: ptp {np.round(travel, 2)}"
    assert np.ptp(u_native) > 0.5 * np.ptp(np.concatenate([lo, hi])), "the PD law should use its ctrl range"
    if contacts:
        assert ncon.max() > 0 and (ncon > 0).mean() > 0.2, "the walker should be touching the ground"
    err = np.abs(q_mjx - q_native)
    assert err.max() < tol, (
        f"{name}: max |q_mjx - q_native| = {err.max():.2e} (per qpos {np.array2string(err.max(0), precision=1)}), "
        f"MJX compile + run {mjx_s:.0f} s")


def test_kd_rule_critically_damps_each_ant_joint():
    """For each of Ant's 8 actuated joints alone: the PD law with the rule's Kd (zeta = 1) returns a 0.1 rad error
    to zero without overshoot, along the analytic critical curve e(t) = e0 (1 + w t) exp(-w t), w = sqrt(g Kp / I).

    Native MuJoCo on a copy of env.mj_model (its solver options and Euler integrator with explicit damping):
    gravity, contacts and joint limits off, every other dof locked by a 1e8 armature, so the joint sees exactly
    its mass-matrix diagonal. The pose is the reference pose qpos0, where JointSpec.inertia is taken (the hip's
    diagonal depends on the ankle angle: 1% lower at brax's reset pose with the ankles at +-1 rad); joint limits
    are off because Ant's ankles sit at 0 there, outside their 30-70 degree ranges. The test joint starts 0.1 rad
    from a target inside its range: u = 0.1 at most, far from the +-1 ctrl limit, so the loop stays linear.

    The joint's passive damping (b = 1) is on top of the rule (which ignores it, as MuJoCo's dampratio does):
    zeta_eff = 1 + b / (2 sqrt(g Kp I)) = 1.04, and the 0.002 s step (w dt = 0.024) adds a lag. Measured on all
    8 joints: no overshoot (0 %; bound 1 % of e0); max deviation from the critical curve 1.66 % of e0 (bound 3 %:
    the b term and the time step); from the continuous response with b included 0.75 % (bound 1.5 %: the time
    step alone); from MuJoCo's semi-implicit Euler recurrence of the same loop (I, g, b, Kp, Kd) 4e-12 (bound
    1e-11: the joint sees exactly the rule's inertia, the lock leaks nothing). Contrast: Kd halved (zeta 0.5,
    0.54 with b) overshoots by 13 %, which the 1 % bound rejects."""
    env = build_env("ant")
    j = env.joints
    assert j.n == 8
    model = copy.deepcopy(env.mj_model)
    model.opt.disableflags |= (mujoco.mjtDisableBit.mjDSBL_GRAVITY | mujoco.mjtDisableBit.mjDSBL_CONTACT
                               | mujoco.mjtDisableBit.mjDSBL_LIMIT)
    dt = model.opt.timestep
    assert dt == pytest.approx(0.002)
    gains = pd.make_gains(j, 1.0)
    e0, t = 0.1, dt * np.arange(1, STEPS + 1)
    rows = []
    for k in range(j.n):
        dof, qadr = j.qvel_idx[k], j.qpos_idx[k]
        m = copy.deepcopy(model)
        m.dof_armature[:] = 1e8
        m.dof_armature[dof] = env.mj_model.dof_armature[dof]
        data = mujoco.MjData(m)
        mujoco.mj_forward(m, data)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, data, full)
        inertia, g, b = full[dof, dof], j.gear[k], j.damping[k]
        assert inertia == pytest.approx(j.inertia[k], rel=1e-12), "the joint should see the rule's inertia"
        target = (j.pos_low[k] + j.pos_high[k]) / 2
        assert j.pos_low[k] + e0 < target < j.pos_high[k] - e0

        def response(kd):
            mujoco.mj_resetData(m, data)
            data.qpos[qadr] = target + e0
            err, ctrl_peak, others = np.empty(STEPS), 0.0, 0.0
            for i in range(STEPS):
                u = gains.kp[k] * (target - data.qpos[qadr]) - kd * data.qvel[dof]
                data.ctrl[:] = 0.0
                data.ctrl[k] = u
                ctrl_peak = max(ctrl_peak, abs(u))
                mujoco.mj_step(m, data)
                err[i] = data.qpos[qadr] - target
                others = max(others, np.abs(np.delete(data.qvel, dof)).max())
            return err, ctrl_peak, others

        kp, kd = float(gains.kp[k]), float(gains.kd[k])
        err, ctrl_peak, others = response(kd)
        assert ctrl_peak < 0.5 * j.ctrl_high[k], "no saturation: the loop must stay linear"
        assert others < 1e-5, "the other dofs should stay locked"
        w = np.sqrt(g * kp / inertia)
        critical = e0 * (1 + w * t) * np.exp(-w * t)
        # the exact continuous response of I e'' + (g Kd + b) e' + g Kp e = 0 from (e0, 0): overdamped by b
        zeta = (g * kd + b) / (2 * np.sqrt(g * kp * inertia))
        assert zeta == pytest.approx(1 + b / (2 * np.sqrt(g * kp * inertia)), rel=1e-6)  # the rule gives zeta 1
        s = np.sqrt(zeta**2 - 1)
        r1, r2 = -w * (zeta - s), -w * (zeta + s)
        damped = e0 * (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r2 - r1)
        # MuJoCo's semi-implicit Euler step of the same loop (damping explicit: Ant disables Euler damping)
        discrete, q, v = np.empty(STEPS), e0, 0.0
        for i in range(STEPS):
            v += dt * (g * (kp * -q - kd * v) - b * v) / inertia
            q += dt * v
            discrete[i] = q
        dev_discrete = np.abs(err - discrete).max() / e0
        overshoot = max(0.0, -err.min()) / e0
        dev_critical = np.abs(err - critical).max() / e0
        dev_damped = np.abs(err - damped).max() / e0
        half_err, _, _ = response(kd / 2)
        half_overshoot = max(0.0, -half_err.min()) / e0
        rows.append((k, overshoot, dev_critical, dev_damped, dev_discrete, half_overshoot, zeta))
        assert abs(err[-1]) < 1e-3 * e0, "the joint should settle on the target"

    summary = "\n".join(f"joint {k}: overshoot {o:.2%}, vs critical {c:.2%}, vs damped {d:.2%}, vs discrete {x:.1e}, "
                        f"zeta 0.5 overshoot {h:.1%}, zeta_eff {z:.3f}" for k, o, c, d, x, h, z in rows)
    print(summary)
    for k, overshoot, dev_critical, dev_damped, dev_discrete, half_overshoot, _ in rows:
        assert overshoot < 0.01, summary
        assert dev_critical < 0.03, summary
        assert dev_damped < 0.015, summary
        assert dev_discrete < 1e-11, summary
        assert half_overshoot > 0.01, summary  # the overshoot bound can fail: zeta 0.5 breaks it


@pytest.mark.slow  # a non-default option (env_options): CI's 20 minutes; run with -m slow
def test_solver_options_reach_mjx_and_a_line_search_cap_keeps_halfcheetah_bits():
    """`env_options` solver overrides set the MuJoCo model and the MJX model alike and reach the physics (2 solver
    iterations, which have not converged, move the trajectory), and a line-search cap of 8 gives HalfCheetah
    bitwise brax's trajectories (cap 50) over 1000 steps of the PD position law with contacts. That is
    the evidence docs/performance.md (section 2.4) gives for the option, not a proof: 18 % of HalfCheetah's line
    searches run 24-25 iterations under cap 50, and every one longer than 4 ended without moving the solver."""
    options = EnvOptions(ls_iterations=8, jacobian="sparse", solver_iterations=2)
    capped = build_env("halfcheetah", options=options)
    for opt in (capped.mj_model.opt, capped.sys.opt):
        assert (int(opt.ls_iterations), int(opt.iterations)) == (8, 2)
    assert capped.mj_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert float(capped.sys.opt.timestep) == pytest.approx(capped.mj_model.opt.timestep) == pytest.approx(0.002)

    default = build_env("halfcheetah")
    assert (default.mj_model.opt.ls_iterations, default.mj_model.opt.iterations) == (50, 4)
    ls_only = build_env("halfcheetah", options=EnvOptions(ls_iterations=8))
    j = default.joints
    gains = pd.make_gains(j, 5.0)
    targets = jnp.asarray(_pd_targets(j, 0.8, 1.0))

    def rollout(env):
        def body(s, target):
            ps = s.pipeline_state
            u = jnp.clip(gains.kp * (target - ps.qpos[j.qpos_idx]) - gains.kd * ps.qvel[j.qvel_idx],
                         j.ctrl_low, j.ctrl_high)
            s = env.step(s, u)
            return s, (s.pipeline_state.qpos, s.pipeline_state._impl.ncon)

        return jax.device_get(jax.jit(lambda s: jax.lax.scan(body, s, targets)[1])(env.reset(jax.random.PRNGKey(3))))

    (q_default, ncon), (q_capped, _), (q_two_iterations, _) = rollout(default), rollout(ls_only), rollout(capped)
    assert (ncon > 0).mean() > 0.2, "the feet should be on the ground"
    assert np.ptp(q_default[:, j.qpos_idx], axis=0).min() > 0.4, "every joint should move"
    # the options are in the stepped model (measured: 2 iterations move HalfCheetah by 0.046 rad in 1000 steps)
    assert np.abs(q_two_iterations - q_default).max() > 1e-3
    np.testing.assert_array_equal(q_capped, q_default)
