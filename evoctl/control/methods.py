"""Which low-level controller each `method` uses (section 5, appendix F), built from a resolved Config.

method           low-level law      rho acts every   network
pd_position      PD position        G steps          -
pd_delta         PD delta position  G steps          -
pd_velocity      PD velocity        G steps          -
pd_int_velocity  PD int. velocity   G steps          -
torque_hf        direct torque      1 step (500 Hz)  -
torque_lf        direct torque      G steps (held)   -
random           direct torque      G steps (held)   - (rho: uniform random actions, never trained)
evocontrol       variant's PD law   G steps          beta_NN, blended by alpha
"""

from __future__ import annotations

from evoctl.control import lowlevel, pd
from evoctl.control.bilevel import BiLevel
from evoctl.envs import make_env

METHOD_LAWS = {
    "pd_position": "position",
    "pd_delta": "delta",
    "pd_velocity": "velocity",
    "pd_int_velocity": "int_velocity",
    "torque_hf": "torque",
    "torque_lf": "torque",
    "random": "torque",
}


def decision_period(cfg) -> int:
    """Low-level steps per rho step: 1 for torque_hf, else G."""
    return 1 if cfg.method == "torque_hf" else cfg.control.G


def build_bilevel(cfg, env=None) -> BiLevel:
    env = env if env is not None else make_env(cfg)
    c = cfg.control
    gains = pd.make_gains(env.joints, c.kp, c.kd, c.damping_ratio, c.kd_at_kp)
    beta = None
    if cfg.method == "evocontrol":
        beta = lowlevel.BetaNet(cfg.variant, int(env.observation_size), env.joints, hidden=cfg.es.hidden)
        law = beta.base_law
    else:
        law = METHOD_LAWS[cfg.method]
    return BiLevel(env, law, gains, decision_period(cfg), c.episode_steps, c.max_velocity, beta)
