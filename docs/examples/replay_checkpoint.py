#!/usr/bin/env python3
"""Replay an evoctl checkpoint in native MuJoCo, without evoctl and without JAX.

Only numpy, pyarrow and mujoco are imported. Everything this script does is specified in
docs/checkpoint-format.md; the section numbers below (§n) point there.

    python docs/examples/replay_checkpoint.py RUN_DIR/checkpoints/ckpt-00000016.parquet \
        --xml evoctl/envs/assets/reacher1d.xml --episodes 8

prints the undiscounted return of each of `evoctl eval`'s episodes (the same episode keys, derived here with a
numpy port of JAX's threefry PRNG, §8) and their mean. As a library:

    ckpt = Checkpoint.read(path)
    replay = Replay(ckpt, xml_path)
    init = eval_initial_states(ckpt.config, episodes=8)[0]   # or your own InitialState
    episode = replay.run_episode(init)                       # episode.ret, episode.q, ...
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import pyarrow.parquet as pq

# ---------------------------------------------------------------------------------------------------------------
# §1 the file: one row per leaf
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class Checkpoint:
    leaves: dict[str, dict[str, np.ndarray]]  # group -> path -> array
    metadata: dict  # {"format", "config", "progress", "evoctl.checkpoint"}

    @classmethod
    def read(cls, path: str | Path) -> "Checkpoint":
        table = pq.read_table(path)
        meta = table.schema.metadata or {}
        version = meta.get(b"evoctl.format_version", b"").decode()
        if version != "1":
            raise ValueError(f"{path}: not an evoctl checkpoint of format_version 1 (got {version!r})")
        metadata = json.loads(meta[b"evoctl.metadata"].decode())
        leaves: dict[str, dict[str, np.ndarray]] = {g: {} for g in json.loads(meta.get(b"evoctl.groups", b"[]"))}
        cols = {c: table.column(c).to_pylist() for c in ("group", "path", "dtype", "shape", "data", "crc32")}
        for g, p, dtype, shape, data, crc in zip(*cols.values()):
            if zlib.crc32(data) != crc:
                raise ValueError(f"{path}: leaf {g}:{p} fails its crc32")
            # typed PRNG keys ("key<fry>") are stored as their raw uint32 key data
            dt = np.dtype(np.uint32) if dtype.startswith("key<") else np.dtype(dtype)
            leaves.setdefault(g, {})[p] = np.frombuffer(data, dtype=dt.newbyteorder("<")).astype(dt).reshape(shape)
        return cls(leaves, metadata)

    @property
    def config(self) -> dict:
        return self.metadata["config"]

    @property
    def state(self) -> dict[str, np.ndarray]:
        return self.leaves["state"]


# ---------------------------------------------------------------------------------------------------------------
# §3 rho: the PPO actor mean and its observation normaliser
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class Rho:
    layers: list[tuple[np.ndarray, np.ndarray]]  # (kernel (in, out), bias) of Dense_0, Dense_1, Dense_2
    obs_mean: np.ndarray
    obs_var: np.ndarray

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray]) -> "Rho":
        p = "ppo/params/params/"
        layers = [
            (state[f"{p}Dense_{i}/kernel"].astype(np.float64), state[f"{p}Dense_{i}/bias"].astype(np.float64))
            for i in range(3)  # Dense_3 is the critic, log_std the Gaussian's: neither acts deterministically
        ]
        return cls(layers, state["ppo/obs_norm/mean"].astype(np.float64), state["ppo/obs_norm/var"].astype(np.float64))

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = (obs - self.obs_mean) / np.sqrt(self.obs_var + 1e-8)
        (w0, b0), (w1, b1), (w2, b2) = self.layers
        h = np.tanh(x @ w0 + b0)
        h = np.tanh(h @ w1 + b1)
        return np.clip(h @ w2 + b2, -1.0, 1.0)  # deterministic: the Gaussian's mean, clipped


# ---------------------------------------------------------------------------------------------------------------
# §4 beta_NN: the flat vector
# ---------------------------------------------------------------------------------------------------------------

# variant -> (observation pieces in order, output kind, base PD law)   (Table 2)
VARIANTS = {
    "full_state": (("s", "a", "e", "q", "qd", "phase"), "torque", "position"),
    "residual_state": (("e", "phase"), "torque", "position"),
    "target_proprio": (("a", "q", "qd", "e", "phase"), "torque", "position"),
    "target": (("a", "q", "qd", "phase"), "torque", "position"),
    "learned_gains": (("s", "a", "q", "qd", "phase"), "gains", "position"),
    "delta_position": (("s", "a", "e", "q", "qd", "phase"), "torque", "delta"),
}
METHOD_LAWS = {
    "pd_position": "position",
    "pd_delta": "delta",
    "pd_velocity": "velocity",
    "pd_int_velocity": "int_velocity",
    "torque_hf": "torque",
    "torque_lf": "torque",
    "random": "torque",
}
GAIN_FLOOR = 1e-4


def unflatten_beta(flat: np.ndarray, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split beta_flat into [(kernel, bias)] per Dense layer, sizes = [in, h, h, h, out].

    The vector is jax.flatten_util.ravel_pytree of {"params": {"Dense_k": {"bias", "kernel"}}}: dict keys in
    sorted order, so per layer k = 0, 1, 2, 3 the bias (out_k values) comes first, then the kernel (in_k x out_k,
    C order: row = input, column = output)."""
    layers, pos = [], 0
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bias = flat[pos : pos + fan_out]
        pos += fan_out
        kernel = flat[pos : pos + fan_in * fan_out].reshape(fan_in, fan_out)
        pos += fan_in * fan_out
        layers.append((kernel.astype(np.float64), bias.astype(np.float64)))
    if pos != flat.size:
        raise ValueError(f"beta_flat has {flat.size} values, the layer sizes {sizes} need {pos}")
    return layers


def mlp(layers, x):
    for w, b in layers[:-1]:
        x = np.tanh(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


# ---------------------------------------------------------------------------------------------------------------
# §5 joints, gains and the PD laws
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class Joints:
    qpos_idx: np.ndarray
    qvel_idx: np.ndarray
    ctrl_low: np.ndarray
    ctrl_high: np.ndarray
    gear: np.ndarray
    pos_low: np.ndarray
    pos_high: np.ndarray
    inertia: np.ndarray

    @property
    def n(self) -> int:
        return len(self.qpos_idx)

    @classmethod
    def of(cls, model: mujoco.MjModel) -> "Joints":
        data = mujoco.MjData(model)  # the reference pose qpos0
        mujoco.mj_forward(model, data)
        full_m = np.zeros((model.nv, model.nv))
        try:
            mujoco.mj_fullM(model, data, full_m)  # current MuJoCo: mj_fullM(m, d, dst)
        except TypeError:
            mujoco.mj_fullM(model, full_m, data.qM)  # older MuJoCo: mj_fullM(m, dst, M)
        j = model.actuator_trnid[:, 0]
        limited = model.jnt_limited[j].astype(bool)
        rng = model.jnt_range[j]
        return cls(
            qpos_idx=model.jnt_qposadr[j].copy(),
            qvel_idx=model.jnt_dofadr[j].copy(),
            ctrl_low=model.actuator_ctrlrange[:, 0].copy(),
            ctrl_high=model.actuator_ctrlrange[:, 1].copy(),
            gear=model.actuator_gear[:, 0].copy(),
            pos_low=np.where(limited, rng[:, 0], -np.pi),
            pos_high=np.where(limited, rng[:, 1], np.pi),
            inertia=np.diag(full_m)[model.jnt_dofadr[j]].copy(),
        )


def pd_gains(joints: Joints, control: dict) -> tuple[np.ndarray, np.ndarray]:
    """Kp from control.kp; Kd from control.kd, else 2 zeta sqrt(g K I) / g with K = control.kd_at_kp if set, else Kp.
    Both are float32 in evoctl."""
    n = joints.n
    kp = np.broadcast_to(np.asarray(control["kp"], np.float64), (n,)).copy()
    if control.get("kd") is None:
        g = joints.gear
        at = kp if control.get("kd_at_kp") is None else np.broadcast_to(np.asarray(control["kd_at_kp"], np.float64), (n,))
        kd = 2.0 * control["damping_ratio"] * np.sqrt(g * at * joints.inertia) / g
    else:
        kd = np.broadcast_to(np.asarray(control["kd"], np.float64), (n,)).copy()
    return kp.astype(np.float32).astype(np.float64), kd.astype(np.float32).astype(np.float64)


def decode(law, a, joints: Joints, max_velocity, q_k):
    a = np.clip(a, -1.0, 1.0)
    mid = (joints.pos_high + joints.pos_low) / 2
    half = (joints.pos_high - joints.pos_low) / 2
    if law == "position":
        return mid + a * half
    if law == "delta":
        return q_k + a * half
    if law in ("velocity", "int_velocity"):
        return a * max_velocity
    if law == "torque":
        return joints.ctrl_low + (a + 1.0) / 2.0 * (joints.ctrl_high - joints.ctrl_low)
    raise ValueError(law)


def errors(law, target, q_int, q, qd):
    if law in ("position", "delta"):
        return target - q, -qd
    if law == "velocity":
        return target - qd, -qd
    if law == "int_velocity":
        return q_int - q, -qd
    return np.zeros_like(q), np.zeros_like(qd)  # torque


# ---------------------------------------------------------------------------------------------------------------
# §8 JAX's threefry PRNG in numpy (jax_threefry_partitionable=True, JAX's default since 0.5), for eval's episodes
# ---------------------------------------------------------------------------------------------------------------

_U32 = np.uint32


def threefry2x32(key: np.ndarray, x0, x1):
    """The Threefry-2x32 hash (20 rounds) of counter pairs (x0, x1) under key (k0, k1). uint32 arithmetic."""
    with np.errstate(over="ignore"):
        k0, k1 = _U32(key[0]), _U32(key[1])
        ks = (k0, k1, k0 ^ k1 ^ _U32(0x1BD11BDA))
        rot = ((13, 15, 26, 6), (17, 29, 16, 24))
        x0 = np.asarray(x0, np.uint32) + ks[0]
        x1 = np.asarray(x1, np.uint32) + ks[1]
        for i in range(5):
            for r in rot[i % 2]:
                x0 = x0 + x1
                x1 = (x1 << _U32(r)) | (x1 >> _U32(32 - r))
                x1 = x0 ^ x1
            x0 = x0 + ks[(i + 1) % 3]
            x1 = x1 + ks[(i + 2) % 3] + _U32(i + 1)
    return x0, x1


def prng_key(seed: int) -> np.ndarray:
    """jax.random.PRNGKey(seed) for a 32-bit seed: [0, seed mod 2^32]."""
    return np.array([0, seed & 0xFFFFFFFF], np.uint32)


def split(key: np.ndarray, n: int) -> np.ndarray:
    """jax.random.split(key, n): key i = threefry(key, (0, i)). Key i does not depend on n."""
    b0, b1 = threefry2x32(key, np.zeros(n, np.uint32), np.arange(n, dtype=np.uint32))
    return np.stack([b0, b1], axis=-1)


def fold_in(key: np.ndarray, data: int) -> np.ndarray:
    b0, b1 = threefry2x32(key, np.zeros(1, np.uint32), np.array([data], np.uint32))
    return np.array([b0[0], b1[0]], np.uint32)


def uniform(key: np.ndarray, shape=(), minval=0.0, maxval=1.0) -> np.ndarray:
    """jax.random.uniform(key, shape, float32, minval, maxval), in float32 like JAX."""
    size = math.prod(shape)
    b0, b1 = threefry2x32(key, np.zeros(size, np.uint32), np.arange(size, dtype=np.uint32))
    bits = b0 ^ b1
    floats = ((bits >> _U32(9)) | _U32(0x3F800000)).view(np.float32) - np.float32(1.0)
    lo, hi = np.float32(minval), np.float32(maxval)
    # XLA contracts floats * (hi - lo) + lo into one fused multiply-add (one rounding): emulate it in float64.
    scaled = (floats.astype(np.float64) * np.float64(hi - lo) + np.float64(lo)).astype(np.float32)
    return np.maximum(lo, scaled).reshape(shape)


def bernoulli(key: np.ndarray, p: float) -> bool:
    return bool(uniform(key)[()] < np.float32(p))


# ---------------------------------------------------------------------------------------------------------------
# §6 environments: initial states, observations, rewards
# ---------------------------------------------------------------------------------------------------------------

def tip_xy(angle, offset) -> np.ndarray:
    """Fingertip (x, y) at joint angle `angle`, computed in float32 as evoctl does."""
    a = np.float32(angle)
    c, s = np.cos(a), np.sin(a)
    return np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]], np.float32)


@dataclass
class InitialState:
    """Where an episode starts. reacher1d: q0, qd0, goal (angle). safety_reacher: obstacle (x, y, z); q0 = 0."""

    q0: float = 0.0
    qd0: float = 0.0
    goal: float = math.pi / 2
    obstacle: tuple[float, float, float] | None = None
    action_key: np.ndarray | None = None  # only the `random` method needs it (§8)


def eval_initial_states(
    config: dict, episodes: int, seed: int | None = None, q_range: tuple[float, float] = (-3.13, 3.13)
) -> list[InitialState]:
    """The initial states of `evoctl eval`'s episodes: keys = split(PRNGKey(eval.seed), episodes); each key ->
    (reset key, action key) = split(key, 2); the reset key is split into 3 for the env's three draws.
    q_range: reacher1d's joint range (reacher1d.xml: joint0 range="-3.13 3.13"; `Replay.eval_initial_states`
    passes the model's)."""
    seed = config["eval"]["seed"] if seed is None else seed
    out = []
    for key in split(prng_key(seed), episodes):
        k_reset, k_act = split(key, 2)
        k1, k2, k3 = split(k_reset, 3)
        opts = config["env_options"]
        if config["env"] == "reacher1d":
            if opts["fixed_goal"]:
                out.append(InitialState(0.0, 0.0, float(np.float32(math.pi / 2)), None, k_act))
                continue
            q0 = uniform(k1, (), q_range[0], q_range[1])[()]
            qd0 = uniform(k2, (), -0.005, 0.005)[()]
            goal = uniform(k3, (), -math.pi, math.pi)[()]
            out.append(InitialState(float(q0), float(qd0), float(goal), None, k_act))
        elif config["env"] == "safety_reacher":
            present = bernoulli(k1, opts["obstacle_prob"])
            angle = uniform(k2, (), 0.35, 1.2)[()]
            radius = uniform(k3, (), 0.06, 0.18)[()]
            xyz = (radius * np.cos(angle), radius * np.sin(angle), 0.0) if present else (0.11, 0.0, -0.3)
            obstacle = tuple(float(np.float32(v)) for v in xyz)  # float32, as in evoctl's qpos
            out.append(InitialState(0.0, 0.0, math.pi / 2, obstacle, k_act))
        else:
            raise ValueError(f"unknown env {config['env']!r}")
    return out


# ---------------------------------------------------------------------------------------------------------------
# §7 the bi-level rollout
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class Episode:
    ret: float  # undiscounted return: the sum of episode_steps low-level rewards
    q: np.ndarray  # (T, n) joint positions at the start of each low-level step
    qd: np.ndarray  # (T, n)
    target: np.ndarray  # (T, n) decoded high-level target in force during each step
    u: np.ndarray  # (T, n) actuator command sent
    reward: np.ndarray  # (T,)
    high_level_action: np.ndarray = field(default_factory=lambda: np.zeros((0,)))  # (ceil(T/G), n)
    high_level_obs: np.ndarray = field(default_factory=lambda: np.zeros((0,)))


class Replay:
    """Both policies of a checkpoint plus the native MuJoCo model they act on."""

    def __init__(self, ckpt: Checkpoint, xml_path: str | Path):
        cfg = self.cfg = ckpt.config
        state = ckpt.state
        self.env = cfg["env"]
        self.method = cfg["method"]
        # <custom> holds brax-only numbers; MuJoCo compiles it and ignores it.
        xml = Path(xml_path).read_text()
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.model.opt.timestep = 1.0 / cfg["control"]["hz"]
        self.data = mujoco.MjData(self.model)
        self.joints = Joints.of(self.model)
        self.dt = float(self.model.opt.timestep)
        c = cfg["control"]
        self.kp, self.kd = pd_gains(self.joints, c)
        self.max_velocity = float(c["max_velocity"])
        self.episode_steps = int(c["episode_steps"])
        self.G = 1 if self.method == "torque_hf" else int(c["G"])
        self.tip_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "fingertip")
        self.tip_offset = self.model.body_pos[self.tip_body][:2].copy()
        if self.env == "safety_reacher":
            self.obstacle_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "obstacle")
            self.goal_xy = tip_xy(np.float32(math.pi / 2), self.tip_offset)

        self.rho = None if self.method == "random" else Rho.from_state(state)
        if self.method == "evocontrol":
            self.pieces, self.output_kind, self.law = VARIANTS[cfg["variant"]]
            obs_size = state["ppo/params/params/Dense_0/kernel"].shape[0]  # 4 (reacher1d) or 5 (safety_reacher)
            n = self.joints.n
            sizes = {"s": obs_size, "a": n, "e": n, "q": n, "qd": n, "phase": 1}
            hidden = int(cfg["es"]["hidden"])
            out = 2 * n if self.output_kind == "gains" else n
            self.beta_layers = unflatten_beta(
                state["beta_flat"], [sum(sizes[p] for p in self.pieces), hidden, hidden, hidden, out]
            )
            self.alpha = float(state["alpha"])
        else:
            self.law = METHOD_LAWS[self.method]
            self.beta_layers = None
            self.alpha = 1.0

    def eval_initial_states(self, episodes: int, seed: int | None = None) -> list[InitialState]:
        q_range = (float(self.joints.pos_low[0]), float(self.joints.pos_high[0]))
        return eval_initial_states(self.cfg, episodes, seed, q_range)

    # --- environment --------------------------------------------------------------------------------------
    def reset(self, init: InitialState):
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if self.env == "reacher1d":
            self.goal_xy = tip_xy(init.goal, self.tip_offset)
            d.qpos[:] = [init.q0, self.goal_xy[0], self.goal_xy[1]]  # the target body sits on its two slides
            d.qvel[:] = [init.qd0, 0.0, 0.0]
        else:
            d.qpos[:] = [0.0, *init.obstacle]
            d.qvel[:] = 0.0
        d.ctrl[:] = 0.0
        mujoco.mj_forward(m, d)

    def contact_force(self) -> float:
        """Sum of |normal force| over the active contacts that involve the obstacle (condim 1: one efc row each).
        After mj_step these are the forces of the forward pass at the start of the step, as in MJX."""
        d, total = self.data, 0.0
        for i in range(d.ncon):
            con = d.contact[i]
            if self.obstacle_geom in (con.geom1, con.geom2) and con.efc_address >= 0:
                total += abs(d.efc_force[con.efc_address])
        return total

    def obs_and_reward(self) -> tuple[np.ndarray, float]:
        d = self.data
        if self.env == "reacher1d":
            tip = d.xpos[self.tip_body, :2]  # after mj_step: the kinematics of the step's start (see §6)
            reward = -float(np.sum((tip - self.goal_xy) ** 2))
            obs = np.array([d.qpos[0], d.qvel[0], self.goal_xy[0], self.goal_xy[1]])
        else:
            force = self.contact_force()
            reward = -abs(d.qpos[0] - math.pi / 2) - math.pi * float(force > 0)
            obs = np.array([d.qpos[0], d.qvel[0], self.goal_xy[0], self.goal_xy[1], force])
        return obs, reward

    # --- policies -----------------------------------------------------------------------------------------
    def high_level_action(self, obs: np.ndarray, init: InitialState, k: int) -> np.ndarray:
        if self.method == "random":
            if init.action_key is None:
                raise ValueError("the random method needs InitialState.action_key (see eval_initial_states)")
            horizon = math.ceil(self.episode_steps / self.G)
            return uniform(split(init.action_key, horizon)[k], (self.joints.n,), -1.0, 1.0).astype(np.float64)
        return self.rho.act(obs)

    def beta_nn(self, s, target, e, edot, q, qd, phase):
        pieces = {"s": s, "a": target, "e": e, "q": q, "qd": qd, "phase": np.array([phase])}
        out = mlp(self.beta_layers, np.concatenate([pieces[p] for p in self.pieces]))
        j = self.joints
        if self.output_kind == "gains":
            g = np.logaddexp(0.0, out) + GAIN_FLOOR  # softplus
            n = j.n
            return np.clip(g[:n] * e + g[n:] * edot, j.ctrl_low, j.ctrl_high)
        return j.ctrl_low + (np.tanh(out) + 1.0) / 2.0 * (j.ctrl_high - j.ctrl_low)

    # --- one episode --------------------------------------------------------------------------------------
    def run_episode(self, init: InitialState) -> Episode:
        m, d, j = self.model, self.data, self.joints
        self.reset(init)
        obs, _ = self.obs_and_reward()
        T, n = self.episode_steps, j.n
        rec = {k: np.zeros((T, n)) for k in ("q", "qd", "target", "u")}
        rewards = np.zeros(T)
        hl_actions, hl_obs = [], []
        q_int = d.qpos[j.qpos_idx].copy()  # int_velocity's integrated target starts at the initial q
        v_prev = np.zeros(n)
        target = None
        for t in range(T):
            q, qd = d.qpos[j.qpos_idx].copy(), d.qvel[j.qvel_idx].copy()
            i = t % self.G
            if i == 0:  # a high-level step: rho sees the current observation, q_k is taken, the target decoded once
                a = self.high_level_action(obs, init, t // self.G)
                hl_actions.append(a)
                hl_obs.append(obs)
                target = decode(self.law, a, j, self.max_velocity, q_k=q)
            e, edot = errors(self.law, target, q_int, q, qd)
            u = target if self.law == "torque" else self.kp * e + self.kd * edot
            u = np.clip(u, j.ctrl_low, j.ctrl_high)
            if self.beta_layers is not None:
                u_nn = self.beta_nn(obs, target, e, edot, q, qd, i / self.G)
                u = np.clip(self.alpha * u + (1.0 - self.alpha) * u_nn, j.ctrl_low, j.ctrl_high)
            d.ctrl[:] = u  # already inside ctrlrange
            mujoco.mj_step(m, d)
            if self.law == "int_velocity":
                q_int = np.clip(q_int + self.dt * (v_prev + target) / 2.0, j.pos_low, j.pos_high)
                v_prev = target
            obs, rewards[t] = self.obs_and_reward()
            rec["q"][t], rec["qd"][t], rec["target"][t], rec["u"][t] = q, qd, target, u
        return Episode(float(rewards.sum()), rec["q"], rec["qd"], rec["target"], rec["u"], rewards,
                       np.asarray(hl_actions), np.asarray(hl_obs))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="a ckpt-*.parquet file")
    ap.add_argument("--xml", required=True, help="the env's MJCF (evoctl/envs/assets/<env>.xml)")
    ap.add_argument("--episodes", type=int, default=None, help="evaluation episodes (default eval.episodes)")
    ap.add_argument("--eval-seed", type=int, default=None, help="default eval.seed")
    ap.add_argument("--q0", type=float, default=None, help="reacher1d: run one episode from this start angle ...")
    ap.add_argument("--qd0", type=float, default=0.0, help="... this start velocity ...")
    ap.add_argument("--goal", type=float, default=math.pi / 2, help="... and this goal angle")
    ap.add_argument("--obstacle", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="safety_reacher: run one episode with the obstacle here")
    args = ap.parse_args(argv)
    ckpt = Checkpoint.read(args.checkpoint)
    replay = Replay(ckpt, args.xml)
    if args.q0 is not None or args.obstacle is not None:
        inits = [InitialState(args.q0 or 0.0, args.qd0, args.goal, tuple(args.obstacle) if args.obstacle else None)]
    else:
        inits = replay.eval_initial_states(args.episodes or ckpt.config["eval"]["episodes"], args.eval_seed)
    returns = [replay.run_episode(init).ret for init in inits]
    for k, r in enumerate(returns):
        print(f"episode {k}: return {r:.6f}")
    print(f"mean return {np.mean(returns):.6f} over {len(returns)} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
