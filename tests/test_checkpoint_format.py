"""docs/checkpoint-format.md is enough to rebuild both policies without evoctl: the standalone replay script
(docs/examples/replay_checkpoint.py: numpy + pyarrow + mujoco only) reproduces `evoctl eval`'s returns from a real
checkpoint in native MuJoCo.

Tolerances. evoctl simulates in MJX (float32), the script in native MuJoCo (float64) with float64 networks. Over
one 1000-step episode the two drift apart by float32 rounding only: ~1e-6 rad in q, ~1e-6 relative in the return
and ~2e-8 in a step's reward here (docs/algorithm.md measures 5e-6 rad for a swinging arm and up to 6e-4 rad after
a hard joint-limit impact). The assertions allow 1e-3 relative in the return, 1e-3 rad in q and 1e-4 in a step's
reward (|dr| <= 2 * 0.22 m * 0.11 m * |dq|): well above float32 noise, and below what a modelling mistake does.
Measured on a tiny checkpoint: kernel before bias in beta_flat moves the return by 94 %, normalising beta_NN's s
by 21 %, phase (i+1)/G instead of i/G by 2.5 %, the raw action instead of the decoded target by 0.6 %, and the
reward's kinematics taken after instead of before the step by 0.14 % (up to 4e-4 in a step's reward).
"""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

from evoctl.config import load_config
from evoctl.control.lowlevel import BetaNet
from evoctl.eval.evaluate import episode_keys, evaluate_returns, trace
from evoctl.io.checkpoint import load_checkpoint, read_metadata
from evoctl.runtime.units import units_for
from evoctl.training import Run

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "checkpoint-format.md"
SCRIPT = ROOT / "docs" / "examples" / "replay_checkpoint.py"
ASSETS = ROOT / "evoctl" / "envs" / "assets"

# configs/tiny.yaml shrunk further, with the paper's 1000-step episodes: 2 sections (final alpha = 1/2, so the
# replay exercises the PD law, beta_NN and the blend), 2 PPO updates a section, one ES generation in section 1.
# Every checkpoint is kept, so a mid-run one (section 0, alpha = 1: the PD law alone) can be replayed too.
SMALL = [
    "checkpoint.keep=100",
    "control.episode_steps=1000",
    "ppo.total_steps=256",
    "ppo.num_envs=8",
    "ppo.num_steps=8",
    "ppo.update_epochs=1",
    "es.sections=2",
    "es.generations=1",
    "es.pop_size=4",
    "es.rollouts=1",
    "eval.episodes=2",
]
EPISODES = 2


def _load_script():
    spec = importlib.util.spec_from_file_location("replay_checkpoint", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["replay_checkpoint"] = mod
    spec.loader.exec_module(mod)
    return mod


rc = _load_script()


class Trained:
    """One real run, trained to the end, opened the way `evoctl eval` opens it, plus evoctl's own evaluation."""

    def __init__(self, root: Path, *overrides: str, with_trace: bool):
        cfg = load_config(ROOT / "configs" / "tiny.yaml", SMALL + list(overrides))
        Run.create(root, cfg).train()
        self.run, self.state, warnings = Run.open(root)  # what `evoctl eval` loads: the newest valid checkpoint
        assert self.state is not None and not warnings
        self.cfg, self.ec = self.run.cfg, self.run.ec
        self.path = self.run.checkpoints.list()[-1]
        self.returns = evaluate_returns(self.ec, self.state, EPISODES, self.cfg.eval.seed)  # evoctl eval --episodes 2
        self.trace = trace(self.ec, self.state, self.cfg.eval.seed) if with_trace else None


@pytest.fixture(scope="module")
def evocontrol_run(tmp_path_factory):
    return Trained(tmp_path_factory.mktemp("ckpt") / "evocontrol", with_trace=True)


def _compare(t: Trained, path: Path, returns: np.ndarray, tr: dict | None):
    ckpt = rc.Checkpoint.read(path)
    replay = rc.Replay(ckpt, ASSETS / f"{t.cfg.env}.xml")
    episodes = [replay.run_episode(init) for init in replay.eval_initial_states(EPISODES)]
    got = np.array([e.ret for e in episodes])
    np.testing.assert_allclose(got, returns, rtol=1e-3)
    assert np.abs(returns).max() > 1.0  # not trivially small returns
    if tr is not None:  # the first evaluation episode, every low-level step
        ep = episodes[0]
        assert tr["q"].shape == ep.q.shape == (t.cfg.control.episode_steps, 1)
        assert np.abs(tr["q"] - ep.q).max() < 1e-3
        assert np.abs(tr["u"] - ep.u).max() < 1e-3
        assert np.abs(tr["high_level_action"] - ep.high_level_action).max() < 1e-3
        assert np.abs(tr["reward"] - ep.reward).max() < 1e-4
        np.testing.assert_allclose(ep.ret, tr["reward"].sum(), rtol=1e-3)


def test_replay_reproduces_evoctl_eval_evocontrol(evocontrol_run):
    t = evocontrol_run
    assert t.cfg.method == "evocontrol" and float(t.state.alpha) == 0.5  # the blend is really exercised
    assert int(t.state.phase) == 2 and float(jnp.abs(t.state.beta_flat).max()) > 0
    _compare(t, t.path, t.returns, t.trace)


def test_replay_of_a_mid_run_checkpoint(evocontrol_run):
    """A checkpoint of section 0's ES phase: the controller in force is (beta_flat, alpha = 1), the PD law alone."""
    t = evocontrol_run
    mid = [p for p in t.run.checkpoints.list() if read_metadata(p)["progress"]["section"] == 0
           and read_metadata(p)["progress"]["phase"] == "es"]
    assert mid, [read_metadata(p)["progress"] for p in t.run.checkpoints.list()]
    groups, _ = load_checkpoint(mid[-1], {"state": units_for(t.cfg).state_shapes()})
    state = jax.tree_util.tree_map(jnp.asarray, groups["state"])
    assert float(state.alpha) == 1.0
    returns = evaluate_returns(t.ec, state, EPISODES, t.cfg.eval.seed)  # the same compiled shapes as above
    assert not np.allclose(returns, t.returns)
    _compare(t, mid[-1], returns, None)


def test_eval_initial_states_and_prng_match_jax(evocontrol_run):
    t = evocontrol_run
    env = t.ec.bilevel.env
    replay = rc.Replay(rc.Checkpoint.read(t.path), ASSETS / "reacher1d.xml")
    inits = replay.eval_initial_states(4)
    # only the draws leave the jit, so XLA drops the physics (a fast compile)
    reset = jax.jit(lambda k: (lambda s: (s.pipeline_state.qpos, s.pipeline_state.qvel, s.info))(env.reset(k)))
    for init, key in zip(inits, episode_keys(t.cfg.eval.seed, 4)):
        k_reset, k_act = jax.random.split(key)
        qpos, qvel, info = (np.asarray(x) if not isinstance(x, dict) else x for x in reset(k_reset))
        assert init.q0 == qpos[0] and init.qd0 == qvel[0]
        assert init.goal == float(info["goal"])
        np.testing.assert_allclose(rc.tip_xy(init.goal, replay.tip_offset), qpos[1:], atol=1e-7)
        assert np.array_equal(init.action_key, np.asarray(k_act))
    # the numpy threefry port, bit for bit
    keys = jax.random.split(jax.random.PRNGKey(1234567), 64)
    assert np.array_equal(rc.split(rc.prng_key(1234567), 64), np.asarray(keys))
    assert np.array_equal(rc.fold_in(np.asarray(keys[5]), 99), np.asarray(jax.random.fold_in(keys[5], 99)))
    uni = jax.jit(jax.vmap(lambda k: jax.random.uniform(k, (3,), minval=-3.13, maxval=3.13)))(keys)
    mine = np.stack([rc.uniform(np.asarray(k), (3,), -3.13, 3.13) for k in keys])
    assert np.array_equal(mine, np.asarray(uni))
    bern = jax.vmap(lambda k: jax.random.bernoulli(k, 0.25))(keys)
    assert [rc.bernoulli(np.asarray(k), 0.25) for k in keys] == list(np.asarray(bern))


@pytest.mark.parametrize("variant", ["full_state", "learned_gains"])
def test_beta_flat_order_is_the_documented_one(variant):
    """ravel_pytree order: per Dense_k (k = 0..3) its bias, then its kernel (in x out, C order)."""
    from evoctl.envs.base import joint_spec, load_model

    net = BetaNet(variant, 4, joint_spec(load_model("reacher1d.xml", brax_custom=False)), hidden=5)
    flat = jax.random.normal(jax.random.PRNGKey(3), (net.num_params,))
    params = net.unravel(flat)["params"]
    out = 2 if variant == "learned_gains" else 1
    layers = rc.unflatten_beta(np.asarray(flat), [net.input_size, 5, 5, 5, out])
    assert sorted(params) == ["Dense_0", "Dense_1", "Dense_2", "Dense_3"]
    for k, (kernel, bias) in enumerate(layers):
        np.testing.assert_array_equal(kernel, np.asarray(params[f"Dense_{k}"]["kernel"]))
        np.testing.assert_array_equal(bias, np.asarray(params[f"Dense_{k}"]["bias"]))
    x = np.linspace(-1, 1, net.input_size)
    np.testing.assert_allclose(rc.mlp(layers, x), np.asarray(net.raw(net.unravel(flat), jnp.asarray(x))), rtol=1e-5, atol=1e-6)


def test_safety_contact_force_matches_mjx():
    """|f_c| in the observation: the obstacle's contact rows of efc_force, read the native way."""
    from evoctl.envs import SafetyReacher

    env = SafetyReacher(1000, 0.002, obstacle_prob=0.5)
    # beyond the fingertip, 0.02 m from link0's axis: link0 (radius 0.01) and the obstacle (0.02) overlap by 1 cm
    obstacle = jnp.asarray([0.16 * np.cos(0.125), 0.16 * np.sin(0.125), 0.0], jnp.float32)
    qpos = jnp.concatenate([jnp.zeros(1), obstacle])
    info = {"obstacle_present": jnp.ones(()), "obstacle_xyz": obstacle}
    s, force = jax.jit(lambda q: (lambda s: (s, env.contact_force(s.pipeline_state)))(
        env._initial_state(q, jnp.zeros(4), info)))(qpos)
    cfg = load_config(ROOT / "configs" / "tiny.yaml", ["env=safety_reacher"]).model_dump(mode="json")
    ckpt = rc.Checkpoint({"state": {}}, {"config": {**cfg, "method": "pd_position"}})
    ckpt.leaves["state"] = {
        "ppo/params/params/Dense_0/kernel": np.zeros((5, 2), np.float32),
        "ppo/params/params/Dense_0/bias": np.zeros(2, np.float32),
        "ppo/params/params/Dense_1/kernel": np.zeros((2, 2), np.float32),
        "ppo/params/params/Dense_1/bias": np.zeros(2, np.float32),
        "ppo/params/params/Dense_2/kernel": np.zeros((2, 1), np.float32),
        "ppo/params/params/Dense_2/bias": np.zeros(1, np.float32),
        "ppo/obs_norm/mean": np.zeros(5, np.float32),
        "ppo/obs_norm/var": np.ones(5, np.float32),
    }
    replay = rc.Replay(ckpt, ASSETS / "safety_reacher.xml")
    replay.reset(rc.InitialState(obstacle=tuple(float(v) for v in obstacle)))
    obs, reward = replay.obs_and_reward()
    assert replay.data.ncon == 1 and obs[4] > 1.0
    np.testing.assert_allclose(obs, np.asarray(s.obs), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(obs[4], float(force), rtol=1e-4)

    # the evaluation episodes' obstacles (bernoulli, then angle and radius), as evoctl's reset draws them
    inits = rc.eval_initial_states({**cfg, "env_options": {"fixed_goal": False, "obstacle_prob": 0.5}}, 8)
    reset = jax.jit(lambda k: (lambda s: (s.pipeline_state.qpos, s.info["obstacle_present"]))(env.reset(k)))
    present = []
    for init, key in zip(inits, episode_keys(cfg["eval"]["seed"], 8)):
        k_reset, _ = jax.random.split(key)
        qpos, on = reset(k_reset)
        np.testing.assert_allclose(init.obstacle, np.asarray(qpos)[1:], rtol=1e-6, atol=1e-7)
        present.append(bool(on))
    assert any(present) and not all(present)


def test_doc_names_every_leaf_and_metadata_key(evocontrol_run):
    doc = DOC.read_text()
    for path in evocontrol_run.run.checkpoints.list():  # every checkpoint of the run, first to last
        table = pq.read_table(path)
        meta = table.schema.metadata
        assert set(meta) == {b"evoctl.format_version", b"evoctl.metadata", b"evoctl.groups"}
        for key in meta:
            assert key.decode() in doc
        metadata = json.loads(meta[b"evoctl.metadata"])
        for key in metadata:
            assert f"`{key}`" in doc, key
        groups = set(table.column("group").to_pylist())
        assert groups == set(json.loads(meta[b"evoctl.groups"])) == {"state"}
        paths = table.column("path").to_pylist()
        top = {p.split("/")[0] for p in paths}
        second = {"/".join(p.split("/")[:2]) for p in paths if p.split("/")[0] in ("ppo", "pgpe")}
        for prefix in sorted(top | second):
            assert re.search(rf"`{re.escape(prefix)}[`/]", doc), f"the doc does not describe leaf prefix {prefix!r}"
        # the leaves the replay reads are named verbatim
        for p in ["beta_flat", "alpha", "ppo/obs_norm/mean", "ppo/obs_norm/var"] + [
            f"ppo/params/params/Dense_{k}/{w}" for k in range(3) for w in ("kernel", "bias")
        ]:
            assert p in paths and f"`{p}`" in doc, p
        for dtype in set(table.column("dtype").to_pylist()):
            assert f"`{dtype}`" in doc, dtype


def test_script_is_standalone_and_its_cli_prints_evals_returns(evocontrol_run):
    t = evocontrol_run
    argv = [str(t.path), "--xml", str(ASSETS / "reacher1d.xml"), "--episodes", str(EPISODES)]
    code = "\n".join([
        "import runpy, sys",
        f"main = runpy.run_path({str(SCRIPT)!r}, run_name='replay')['main']",
        f"status = main({argv!r})",
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'evoctl', 'flax', 'brax'))",
        "assert not bad, bad",
        "sys.exit(status)",
    ])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd="/")
    assert out.returncode == 0, out.stderr
    printed = [float(x) for x in re.findall(r"episode \d+: return (\S+)", out.stdout)]
    np.testing.assert_allclose(printed, t.returns, rtol=1e-3)
    mean = float(re.search(r"mean return (\S+)", out.stdout).group(1))
    assert mean == pytest.approx(float(np.mean(t.returns)), rel=1e-3)
