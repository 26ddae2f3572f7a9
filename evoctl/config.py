"""Run configuration: pydantic models whose defaults are the paper's values (appendices E-G, F.1).

YAML in, one resolved `Config` out. Smaller budgets are configs, never code paths. Every error is turned into
one line naming the field (`ConfigError`), which the CLI prints and exits with status 2.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

METHODS = (
    "evocontrol",
    "pd_position",
    "pd_delta",
    "pd_velocity",
    "pd_int_velocity",
    "torque_hf",
    "torque_lf",
    "random",
)
# The paper's row labels (Tables 3-5); evoctl.eval adds the variant to evocontrol's and the rate to the torque ones'.
METHOD_LABELS = {
    "evocontrol": "EvoControl",
    "pd_position": "Fixed Cont. - PD Position",
    "pd_delta": "Fixed Cont. - PD Position Delta",
    "pd_velocity": "Fixed Cont. - PD Velocity",
    "pd_int_velocity": "Fixed Cont. - PD Int. Velocity",
    "torque_hf": "Direct Torque Cont. - High Freq.",
    "torque_lf": "Direct Torque Cont. - Low Freq.",
    "random": "Fixed Cont. - Random",
}
# evoctl's reachers (appendices E.2-E.3) and brax's suite (Table 3, appendix E.1); evoctl.envs builds them.
ENVS = (
    "reacher1d",
    "safety_reacher",
    "ant",
    "halfcheetah",
    "hopper",
    "humanoid",
    "humanoidstandup",
    "inverted_pendulum",
    "inverted_double_pendulum",
    "pusher",
    "reacher",
    "walker2d",
)
ENV_LABELS = {  # the paper's names (Table 3)
    "reacher1d": "Reacher 1D",
    "safety_reacher": "Safety Critical Reacher",
    "ant": "Ant",
    "halfcheetah": "HalfCheetah",
    "hopper": "Hopper",
    "humanoid": "Humanoid",
    "humanoidstandup": "HumanoidStandup",
    "inverted_pendulum": "InvertedPendulum",
    "inverted_double_pendulum": "InvertedDoublePendulum",
    "pusher": "Pusher",
    "reacher": "Reacher",
    "walker2d": "Walker2d",
}
VARIANTS = ("full_state", "residual_state", "target_proprio", "target", "learned_gains", "delta_position")
VARIANT_LABELS = {
    "full_state": "Full State",
    "residual_state": "Residual State",
    "target_proprio": "Target + Proprio.",
    "target": "Target",
    "learned_gains": "Learned Gains",
    "delta_position": "Delta Position",
}


class ConfigError(ValueError):
    """A bad configuration, described in one line that names the field."""


class _Strict(BaseModel):
    # Unknown keys are errors: a typo must not silently fall back to a default.
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ControlConfig(_Strict):
    hz: float = Field(500.0, gt=0, description="low-level (physics) frequency; dt = 1/hz")
    G: int = Field(16, gt=0, description="low-level steps per high-level step (31.25 Hz at 500 Hz)")
    episode_steps: int = Field(1000, gt=0, description="low-level steps per episode")
    kp: float | list[float] = Field(1.0, description="proportional gain (per joint or one for all)")
    kd: float | list[float] | None = Field(None, description="derivative gain; None derives it from damping_ratio")
    damping_ratio: float = Field(1.0, gt=0, description="zeta for the Kd rule (1 = critically damped)")
    kd_at_kp: float | list[float] | None = Field(
        None, description="derive Kd at this Kp instead of kp (Table 5 varies Kp alone, keeping the Kd tuned at Kp = 1)")
    max_velocity: float = Field(3.14159265, gt=0, description="rad/s of a velocity target at |a| = 1")

    @field_validator("kp", "kd", "kd_at_kp")
    @classmethod
    def _non_negative(cls, v):
        values = v if isinstance(v, list) else [v]
        if any(x is not None and x < 0 for x in values):
            raise ValueError("gains must be non-negative")
        return v


class EnvOptions(_Strict):
    fixed_goal: bool = Field(False, description="reacher1d: goal pi/2 from q=0 (appendix I.1 exploration setup)")
    obstacle_prob: float = Field(0.25, ge=0, le=1, description="safety_reacher: probability the obstacle is in the path")


class PPOConfig(_Strict):
    total_steps: int = Field(1_000_000, gt=0, description="high-level (rho) steps over the whole run")
    num_envs: int = Field(1024, gt=0)
    num_steps: int = Field(10, gt=0, description="high-level steps per rollout")
    lr: float = Field(3e-4, gt=0)
    update_epochs: int = Field(4, gt=0)
    num_minibatches: int = Field(8, gt=0)
    gamma: float = Field(0.99, ge=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip_eps: float = Field(0.2, ge=0)
    ent_coef: float = Field(0.0, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    normalize_reward: bool = Field(True, description="PureJaxRL's NORMALIZE_ENV scales rewards by a running return std")
    hidden: int = Field(256, gt=0, description="width of the 2-layer tanh trunk")

    @model_validator(mode="after")
    def _divisible(self):
        if (self.num_envs * self.num_steps) % self.num_minibatches:
            raise ValueError("num_envs * num_steps must be divisible by num_minibatches")
        return self


class ESConfig(_Strict):
    sections: int = Field(8, gt=0, description="K: PPO/ES sections per run")
    generations: int = Field(8, gt=0, description="PGPE generations per section")
    pop_size: int = Field(512, gt=0)
    rollouts: int = Field(16, gt=0, description="episodes per member; fitness is their mean return")
    center_lr: float = Field(0.05, gt=0)
    std_lr: float = Field(0.1, ge=0)
    init_std: float = Field(0.1, gt=0)
    std_max_change: float = Field(0.2, ge=0)
    anneal: Literal["linear", "none"] = "linear"
    pick: Literal["best", "center"] = Field(
        "center", description="beta_NN after a section (Algorithm 2 line 19's best parameter set): the PGPE centre, as "
        "EvoJAX's best_params the paper used, or `best`, the best noisy member of the section's generations")
    hidden: int = Field(256, gt=0, description="width of beta_NN's 3 tanh layers")
    chunk: int = Field(512, gt=0, description="members evaluated per compiled call (fixed shape => reproducible); one call per generation on a GPU, smaller on CPU")

    @field_validator("pop_size")
    @classmethod
    def _even(cls, v):
        if v % 2:
            raise ValueError("must be even (antithetic pairs)")
        return v


def workers_setting(value, field: str = "service.workers"):
    """A worker count as a user writes it: a positive number or 'auto' (the one check, for the config and --workers)."""
    if value == "auto":
        return value
    n = value if isinstance(value, int) and not isinstance(value, bool) else int(value) if str(value).isdigit() else 0
    if n < 1:
        raise ConfigError(f"{field}: expected a positive number or 'auto', got {value!r}")
    return n


class ServiceConfig(_Strict):
    workers: int | Literal["auto"] = "auto"
    address: str | None = None
    worker_timeout_s: float = Field(600.0, gt=0)
    no_worker_timeout_s: float = Field(300.0, gt=0)
    dashboard_host: str = "127.0.0.1"

    @field_validator("workers", mode="before")
    @classmethod
    def _workers(cls, v):
        try:
            return workers_setting(v)
        except ConfigError as err:
            raise ValueError(str(err).removeprefix("service.workers: ")) from None


class CheckpointConfig(_Strict):
    every: Literal["generation", "section"] = "generation"
    keep: int = Field(3, gt=0)
    ppo_every: int = Field(4, gt=0, description="PPO updates between checkpoints inside a PPO phase")


class EvalConfig(_Strict):
    episodes: int = Field(128, gt=0, description="appendix H: 128 rollouts with distinct seeds")
    seed: int = Field(1_000_003, description="evaluation episodes' seed: the same episodes for every run")
    final_alpha: Literal["section", "zero"] = Field(
        "section", description="the evaluated controller's alpha: the last section's (1/K, what it was evolved at) "
        "or 0 (Algorithm 2's final alpha <- 1 - K/K: beta_NN alone); both come from the same trained state")


class Config(_Strict):
    env: Literal[ENVS] = "reacher1d"  # type: ignore[valid-type]
    method: Literal[METHODS] = "evocontrol"  # type: ignore[valid-type]
    variant: Literal[VARIANTS] = "full_state"  # type: ignore[valid-type]
    seed: int = 0
    seeds: list[int] | None = Field(None, description="train these seeds together in one run (replaces seed)")
    env_options: EnvOptions = EnvOptions()
    control: ControlConfig = ControlConfig()
    ppo: PPOConfig = PPOConfig()
    es: ESConfig = ESConfig()
    service: ServiceConfig = ServiceConfig()
    checkpoint: CheckpointConfig = CheckpointConfig()
    eval: EvalConfig = EvalConfig()

    @field_validator("seeds")
    @classmethod
    def _distinct_seeds(cls, v):
        if v is not None:
            if not v:
                raise ValueError("expected at least one seed")
            if len(set(v)) != len(v):
                raise ValueError(f"each seed once, got {v}")
        return v

    def seed_config(self, seed: int) -> "Config":
        """The config of one seed of a group: an ordinary single-seed run's."""
        return self.model_copy(update={"seed": seed, "seeds": None})

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True)


def _first_error(err: ValidationError) -> str:
    e = err.errors()[0]
    field = ".".join(str(p) for p in e["loc"] if not str(p).startswith("function-after")) or "config"
    msg = e["msg"].removeprefix("Value error, ")  # pydantic's prefix for a validator's own message
    if e["type"] == "extra_forbidden":
        msg = "unknown key"
    elif e["type"] == "literal_error":
        msg = f"unknown value {e.get('input')!r}; expected {msg.removeprefix('Input should be ')}"
    return f"{field}: {msg}"


def _parse_value(text: str) -> Any:
    """`--set` values are YAML scalars: 1e-3, true, [1, 2], null."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for p in parts[:-1]:
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{key}: {p} is not a section")
            node = child
        node[parts[-1]] = _parse_value(value)
    return data


def from_dict(data: dict) -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_first_error(err)) from None


def with_overrides(cfg: Config, overrides: list[str]) -> Config:
    """`cfg` with `--set`-style overrides applied, validated as a whole."""
    return from_dict(apply_overrides(cfg.model_dump(mode="json"), overrides)) if overrides else cfg


def load_config(path: str | Path | None, overrides: list[str] | None = None, seed: int | None = None) -> Config:
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: no such config file")
        try:
            loaded = yaml.safe_load(p.read_text())
        except yaml.YAMLError as err:
            raise ConfigError(f"{p}: not valid YAML ({str(err).splitlines()[0]})") from None
        if loaded is None:
            raise ConfigError(f"{p}: config file is empty")
        if not isinstance(loaded, dict):
            raise ConfigError(f"{p}: expected a mapping of keys at the top level")
        data = loaded
    data = apply_overrides(data, overrides or [])
    if seed is not None:
        data["seed"] = seed
    return from_dict(data)
