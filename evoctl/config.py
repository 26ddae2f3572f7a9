"""Run configuration: pydantic models whose defaults are the paper's values (appendices E-G, F.1).

YAML in, one resolved `Config` out. Smaller budgets are configs, never code paths. Every problem of a config is turned
into one line naming its field, all of them at once (`ConfigError`), which the CLI prints and exits with status 2;
an unknown key gets the nearest known one as a suggestion.
"""

from __future__ import annotations

import copy
import difflib
import json
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (AfterValidator, BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator,
                      model_validator)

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
REACHERS = ENVS[:2]  # built from evoctl's own MJCF; the rest are brax's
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

# Training ablations of appendix J that a report keeps apart from the plain method: (key, value) -> what the row's
# label adds, in the order the label lists them (a run with none of them is the paper's method).
ABLATION_LABELS = {
    ("low_level", "ppo"): "beta by PPO (J.1)",
    ("high_level", "pgpe"): "rho by PGPE (J.8)",
    ("budget", "low_level_steps"): "low-level-step budget (J.3.1)",
    ("budget", "sequential_steps"): "sequential-step budget (J.3.2)",
}


def ablations(cfg) -> tuple[str, ...]:
    """The `ABLATION_LABELS` keys `cfg` sets, as `key=value` (empty for the paper's method)."""
    return tuple(f"{k}={v}" for k, v in ABLATION_LABELS if getattr(cfg, k) == v)


class ConfigError(ValueError):
    """A bad configuration: one line per problem, each naming its field (all of a config's problems at once)."""


class _Strict(BaseModel):
    # Unknown keys are errors: a typo must not silently fall back to a default.
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ControlConfig(_Strict):
    hz: float = Field(500.0, gt=0, description="low-level (physics) frequency; dt = 1/hz")
    G: int = Field(16, gt=0, description="low-level steps per high-level step (31.25 Hz at 500 Hz)")
    episode_steps: int = Field(1000, gt=0, description="low-level steps per episode")
    kp: float | list[float] = Field(1.0, description="proportional gain (per joint or one for all)")
    kd: float | list[float] | None = Field(None, description="derivative gain; null derives it from damping_ratio")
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
    tip_radius: float | None = Field(
        None, gt=0, description="reacher1d: the reward's tip radius in m; default the MJCF's fingertip (0.11). 0.2, "
        "link0's end, gives the paper's Table 24 returns (benchmarks/results/README.md); R is the same either way")
    obstacle_prob: float = Field(0.25, ge=0, le=1, description="safety_reacher: probability the obstacle is in the path")
    # MJX solver options of a Brax suite env; None keeps the model's own (brax's). docs/performance.md (section 2.4)
    # has what each measured: they trade exactness for speed, which MuJoCo's defaults do not.
    jacobian: Literal["dense", "sparse", "auto"] | None = Field(
        None, description="suite envs: MJX's constraint Jacobian / mass matrix layout (sparse: no batched Cholesky)")
    solver_iterations: int | None = Field(None, gt=0, description="suite envs: constraint solver iterations")
    ls_iterations: int | None = Field(None, gt=0, description="suite envs: line-search iterations per solver iteration")

    def solver_options(self) -> dict:
        """The MJX solver options set here, as MjOption fields (empty: the model's own)."""
        return {opt: getattr(self, key) for key, opt in SOLVER_OPTIONS.items() if getattr(self, key) is not None}


SOLVER_OPTIONS = {"jacobian": "jacobian", "solver_iterations": "iterations", "ls_iterations": "ls_iterations"}


class PPOConfig(_Strict):
    total_steps: int = Field(1_000_000, gt=0, description="high-level (rho) steps over the whole run")
    num_envs: int = Field(1024, gt=0, description="parallel training environments of a PPO rollout")
    num_steps: int = Field(10, gt=0, description="high-level steps per rollout")
    lr: float = Field(3e-4, gt=0, description="Adam's learning rate")
    update_epochs: int = Field(4, gt=0, description="passes over each rollout per update")
    num_minibatches: int = Field(8, gt=0, description="minibatches per epoch (num_envs * num_steps must divide by it)")
    gamma: float = Field(0.99, ge=0, le=1, description="discount factor per high-level step")
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE's lambda")
    clip_eps: float = Field(0.2, ge=0, description="PPO's ratio clipping (and the value clipping)")
    ent_coef: float = Field(0.0, ge=0, description="entropy bonus weight")
    vf_coef: float = Field(0.5, ge=0, description="value loss weight")
    max_grad_norm: float = Field(0.5, gt=0, description="gradients clipped to this global norm")
    normalize_reward: bool = Field(True, description="PureJaxRL's NORMALIZE_ENV scales rewards by a running return std")
    hidden: int = Field(256, gt=0, description="width of the 2-layer tanh trunk")

    @model_validator(mode="after")
    def _divisible(self):
        if (self.num_envs * self.num_steps) % self.num_minibatches:
            raise ValueError("num_envs * num_steps must be divisible by num_minibatches")
        return self


class LowLevelPPOConfig(PPOConfig):
    """PPO of the low level (`low_level: ppo`, appendix J.1): the high level's hyperparameters (F.1), with one env
    step a low-level (500 Hz) step."""

    total_steps: int | None = Field(
        None, gt=0, description="low-level (500 Hz) steps the low level's PPO takes over the whole run; null: "
        "ppo.total_steps x control.G (J.1: 1M x G)")
    hidden: int = Field(256, gt=0, description="width of the critic's 2-layer tanh trunk (the actor is beta_NN)")


def _even(v: int) -> int:
    if v % 2:
        raise ValueError("must be even (antithetic pairs)")
    return v


EvenPopulation = Annotated[int, AfterValidator(_even)]  # a PGPE population: antithetic pairs


class PGPESearch(_Strict):
    """PGPE's search settings (the paper's EvoJAX values), the same for beta_NN's ES (`es`) and rho's (`rho_es`)."""

    center_lr: float = Field(0.05, gt=0, description="Adam's learning rate for the search centre")
    std_lr: float = Field(0.1, ge=0, description="learning rate of the search std")
    init_std: float = Field(0.1, gt=0, description="the search std at the start")
    std_max_change: float = Field(0.2, ge=0, description="largest relative change of the std per generation")


class ESConfig(PGPESearch):
    sections: int = Field(8, gt=0, description="K: PPO/ES sections per run")
    generations: int = Field(8, gt=0, description="PGPE generations per section")
    pop_size: EvenPopulation = Field(512, gt=0, description="PGPE population (antithetic pairs: even)")
    rollouts: int = Field(16, gt=0, description="episodes per member; fitness is their mean return")
    anneal: Literal["linear", "none"] = Field(
        "linear", description="alpha schedule: linear (alpha_k = 1 - k/K) or none (alpha = 0, the J.4 ablation)")
    init_center: Literal["network", "zeros"] = Field(
        "network", description="PGPE's first centre for beta_NN: flax's initialisers (a random network), or zeros "
        "(EvoJAX's PGPE given no initial parameters: the centre's network outputs the middle of the actuator range). "
        "beta_NN's PPO (low_level: ppo) always starts from flax's initialisers")
    alpha_step: Literal["after_es", "before_es"] = Field(
        "after_es", description="when alpha steps down under linear annealing: after a section's ES, so the next "
        "section's PPO is the first to act with the new alpha; or between a section's PPO and its ES (Algorithm 2's "
        "line 21 beta, built before line 22 steps alpha: the PPO keeps the blend the last ES evolved beta_NN at)")
    obs_norm: Literal["none", "first_es"] = Field(
        "none", description="beta_NN's inputs as they are, or standardised (EvoJAX's ObsNormalizer: mean and variance, "
        "clipped to +-5) by statistics taken once, from the PD law's episodes at the first ES phase's start, and kept "
        "for the run (evocontrol under low_level: pgpe)")
    pick: Literal["best", "center"] = Field(
        "center", description="beta_NN after a section (Algorithm 2 line 19's best parameter set): the PGPE centre, as "
        "EvoJAX's best_params the paper used, or `best`, the best noisy member of the section's generations")
    hidden: int = Field(256, gt=0, description="width of beta_NN's 3 tanh layers")
    chunk: int = Field(512, gt=0, description="members evaluated per compiled call (fixed shape => reproducible); one call per generation on a GPU, smaller on CPU")


def workers_setting(value, field: str = "service.workers"):
    """A worker count as a user writes it: a positive number or 'auto' (the one check, for the config and --workers)."""
    if value == "auto":
        return value
    n = value if isinstance(value, int) and not isinstance(value, bool) else int(value) if str(value).isdigit() else 0
    if n < 1:
        raise ConfigError(f"{field}: expected a positive number or 'auto', got {value!r}")
    return n


class RhoESConfig(PGPESearch):
    """PGPE of the high-level policy rho (`high_level: pgpe`, appendix J.8): its sizes and search settings."""

    generations: int = Field(8, gt=0, description="rho's PGPE generations per section (with es.sections: K x this)")
    pop_size: EvenPopulation = Field(256, gt=0, description="rho's PGPE population (antithetic pairs: even)")
    rollouts: int = Field(1, gt=0, description="episodes per member; fitness is their mean return")
    chunk: int = Field(512, gt=0, description="members evaluated per compiled call (fixed shape => reproducible)")


class ServiceConfig(_Strict):
    workers: int | Literal["auto"] = Field(
        "auto", description="ES workers: a number, or auto (one per GPU, else per CPU, following the cluster)")
    address: str | None = Field(None, description="Ray cluster to join (else RAY_ADDRESS, else a local Ray)")
    worker_timeout_s: float = Field(600.0, gt=0, description="seconds an ES worker may take on its slice before the "
                                    "slice is rerun elsewhere (the PPO learner: before the run stops)")
    no_worker_timeout_s: float = Field(300.0, gt=0, description="the run fails after this long without any ES worker")
    dashboard_host: str = Field("127.0.0.1", description="where a local Ray's dashboard listens (it can run jobs)")

    @field_validator("workers", mode="before")
    @classmethod
    def _workers(cls, v):
        try:
            return workers_setting(v)
        except ConfigError as err:
            raise ValueError(str(err).removeprefix("service.workers: ")) from None


class CheckpointConfig(_Strict):
    every: Literal["generation", "section"] = Field(
        "generation",
        description="checkpoint after every ES generation, or only at phase and section ends (and ppo_every)")
    keep: int = Field(3, gt=0, description="newest checkpoints kept (the best-scoring one is kept as well)")
    ppo_every: int = Field(4, gt=0, description="PPO updates between checkpoints inside a PPO phase")


class EvalConfig(_Strict):
    episodes: int = Field(128, gt=0, description="appendix H: 128 rollouts with distinct seeds")
    seed: int = Field(1_000_003, description="evaluation episodes' seed: the same episodes for every run")
    final_alpha: Literal["section", "zero"] = Field(
        "section", description="the evaluated controller's alpha: the last section's (1/K, what it was evolved at) "
        "or 0 (Algorithm 2's final alpha <- 1 - K/K: beta_NN alone); both come from the same trained state")
    every: int = Field(
        4, ge=0, description="learning curve (Figures 3-12): evaluate the policy being trained, rho acting with its "
        "mode, after every this many PPO updates (counted over the run), at the start, at the end and after each "
        "section that evolved beta_NN; recorded as metrics kind `eval`; 0 = off. Never changes the training")
    curve_episodes: int = Field(
        16, gt=0, description="learning curve: episodes of each evaluation during training (keys split from "
        "eval.seed: the same episodes at every point and in every run)")


class Config(_Strict):
    env: Literal[ENVS] = Field(  # type: ignore[valid-type]
        "reacher1d", description="the environment (evoctl envs lists them)")
    method: Literal[METHODS] = Field(  # type: ignore[valid-type]
        "evocontrol", description="evocontrol, or a baseline: a fixed PD law, direct torque or random actions")
    variant: Literal[VARIANTS] = Field(  # type: ignore[valid-type]
        "full_state", description="evocontrol's beta_NN inputs and outputs (Table 2)")
    low_level: Literal["pgpe", "ppo"] = Field(
        "pgpe", description="what trains evocontrol's beta_NN: pgpe (neuroevolution, Algorithm 2) or ppo (the J.1 "
        "ablation: PPO at 500 Hz, settings in low_ppo)")
    high_level: Literal["ppo", "pgpe"] = Field(
        "ppo", description="how rho is trained: PPO (the paper), or PGPE over rho's actor network (the J.8 "
        "ablation; sizes in rho_es; ppo.* then sets only the network's width)")
    budget: Literal["rho_steps", "low_level_steps", "sequential_steps"] = Field(
        "rho_steps", description="a baseline's training budget: ppo.total_steps rho steps (the paper's main "
        "results), or as many low-level env steps (J.3.1) or sequential ones (J.3.2) as an EvoControl run of "
        "budget_pop_size members with this config's es sizes and ppo.total_steps (docs/algorithm.md)")
    budget_pop_size: int | None = Field(
        None, gt=0, description="the es.pop_size of the EvoControl run a `budget` other than rho_steps matches")
    seed: int = Field(0, description="training seed")
    seeds: list[int] | None = Field(None, description="train these seeds together in one run (replaces seed)")
    env_options: EnvOptions = Field(EnvOptions(), description="options of one environment")
    control: ControlConfig = Field(ControlConfig(), description="the bi-level controller: rates and PD gains")
    ppo: PPOConfig = Field(PPOConfig(), description="PPO, the high-level policy rho")
    es: ESConfig = Field(ESConfig(), description="EvoControl's sections and PGPE, the low-level network beta_NN")
    low_ppo: LowLevelPPOConfig = Field(LowLevelPPOConfig(), description="PPO of beta_NN at 500 Hz (low_level: ppo)")
    rho_es: RhoESConfig = Field(RhoESConfig(), description="PGPE of rho, with high_level: pgpe (appendix J.8)")
    service: ServiceConfig = Field(ServiceConfig(), description="where the work runs (Ray); never changes results")
    checkpoint: CheckpointConfig = Field(CheckpointConfig(), description="checkpoint cadence; never changes results")
    eval: EvalConfig = Field(EvalConfig(), description="evoctl eval's defaults")

    @field_validator("low_level")
    @classmethod
    def _low_level_needs_evocontrol(cls, v, info: ValidationInfo):
        method = info.data.get("method")  # absent when the method itself is invalid (that error is reported)
        if v != "pgpe" and method is not None and method != "evocontrol":
            raise ValueError(f"{v} trains evocontrol's beta_NN; method {method} has no low-level network "
                             "(use method: evocontrol, or leave low_level: pgpe)")
        return v

    @field_validator("seeds")
    @classmethod
    def _distinct_seeds(cls, v):
        if v is not None:
            if not v:
                raise ValueError("expected at least one seed")
            if len(set(v)) != len(v):
                raise ValueError(f"each seed once, got {v}")
        return v

    @model_validator(mode="after")
    def _budget_and_high_level(self):
        # Each rule names the key at fault (pydantic reports a model validator's error at `config`).
        if self.budget != "rho_steps":
            if self.method == "evocontrol":
                raise ValueError("budget: a budget rule sets a baseline's steps; EvoControl's are its own "
                                 "(set es.pop_size)")
            if self.high_level != "ppo":
                raise ValueError("budget: a budget rule sets PPO's rho steps; with high_level: pgpe the steps "
                                 "are rho_es's")
            if self.budget_pop_size is None:
                raise ValueError(f"budget_pop_size: required with budget: {self.budget}")
        elif self.budget_pop_size is not None:
            raise ValueError("budget_pop_size: only used with budget: low_level_steps or sequential_steps")
        if self.high_level == "pgpe" and self.method == "random":
            raise ValueError("high_level: random has no rho to train")
        if self.es.obs_norm != "none" and (self.method != "evocontrol" or self.low_level != "pgpe"):
            raise ValueError("es.obs_norm: standardises the inputs of the beta_NN PGPE evolves (method: evocontrol, "
                             "low_level: pgpe)")
        solver_keys = [k for k in SOLVER_OPTIONS if getattr(self.env_options, k) is not None]
        if self.env in REACHERS and solver_keys:
            raise ValueError(f"env_options.{solver_keys[0]}: only the Brax suite envs take solver options; "
                             f"{self.env}'s are in its MJCF")
        return self

    def seed_config(self, seed: int) -> "Config":
        """The config of one seed of a group: an ordinary single-seed run's."""
        return self.model_copy(update={"seed": seed, "seeds": None})

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True)


# Keys that cannot change what a run computes: where its work runs, how often it is checkpointed, and the learning
# curve's evaluations (they read the state and draw from eval.seed, never the training's keys). A run may continue
# (`evoctl train` on its run directory, `evoctl resume --set`) with other values of these, and only these. An entry is
# a section (all its keys) or one dotted key.
RESULT_FREE = ("service", "checkpoint", "eval.every", "eval.curve_episodes")


def result_free(key: str) -> bool:
    """Whether the dotted config key `key` cannot change a run's results (it is, or lies under, a RESULT_FREE entry)."""
    return any(key == k or key.startswith(k + ".") for k in RESULT_FREE)


def result_free_text() -> str:
    """RESULT_FREE as a user reads it: `service.*, checkpoint.*, eval.every, eval.curve_episodes`."""
    return ", ".join(k if "." in k else f"{k}.*" for k in RESULT_FREE)


def without_result_free(cfg: "Config") -> "Config":
    """`cfg` with every RESULT_FREE key at its default: what two configs that compute the same run share."""
    data = cfg.model_dump(mode="json")
    defaults = Config().model_dump(mode="json")
    for key in RESULT_FREE:
        *parents, last = key.split(".")
        node, default = data, defaults
        for p in parents:
            node, default = node[p], default[p]
        node[last] = default[last]
    return Config.model_validate(data)


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """A nested config dict as {dotted key: value}."""
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def result_differences(a: Config, b: Config) -> list[str]:
    """The dotted keys, outside RESULT_FREE, whose values differ between `a` and `b`."""
    fa, fb = flatten(a.model_dump(mode="json")), flatten(b.model_dump(mode="json"))
    return [k for k in fa if not result_free(k) and fa[k] != fb.get(k)]


# --- describing the config --------------------------------------------------------------------------------------
def _type_text(annotation) -> str:
    """A field's type as a user reads it: `int`, `float or list of float`, `one of 'linear', 'none'`."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args) if len(args) > 1 else repr(args[0])
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a) for a in args)
    if origin is list:
        return f"list of {_type_text(args[0])}"
    if annotation is type(None):
        return "null"
    return getattr(annotation, "__name__", str(annotation))


_BOUNDS = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))


def _bounds_text(metadata) -> str:
    out = []
    for m in metadata:
        for attr, sign in _BOUNDS:
            if getattr(m, attr, None) is not None:
                out.append(f"{sign} {getattr(m, attr)}")
    return ", ".join(out)


def _yaml_value(v) -> str:
    """A value as YAML writes it in flow style (a scalar, or a list in brackets)."""
    return yaml.safe_dump([v], default_flow_style=True, width=10_000).strip()[1:-1]


def describe(cfg: Config) -> str:
    """`cfg` as commented YAML: above each key its description, type and default. The text loads back as `cfg`."""
    lines: list[str] = []

    def walk(model: type[BaseModel], values: dict, indent: str) -> None:
        for name, f in model.model_fields.items():
            sub = _model_of(f.annotation)
            if sub is not None:
                lines.append(f"{indent}# {f.description}" if f.description else f"{indent}#")
                lines.append(f"{indent}{name}:")
                walk(sub, values[name], indent + "  ")
                continue
            kind = _type_text(f.annotation)
            bounds = _bounds_text(f.metadata)
            about = [f.description] if f.description else []
            about.append(f"{kind}{' ' + bounds if bounds else ''}; default {_yaml_value(f.get_default())}")
            lines.append(f"{indent}# {'. '.join(about)}")
            lines.append(f"{indent}{name}: {_yaml_value(values[name])}")

    walk(Config, cfg.model_dump(mode="json"), "")
    return "\n".join(lines) + "\n"


# --- errors -----------------------------------------------------------------------------------------------------
def _model_of(annotation) -> type[BaseModel] | None:
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


def _field_path(loc: tuple) -> list[str]:
    """The config keys a pydantic error location names (union members and list indices after a key dropped)."""
    model, path = Config, []
    for part in loc:
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            break
        path.append(part)
        model = _model_of(model.model_fields[part].annotation)
    return path


def config_keys(model: type[BaseModel] = Config, prefix: str = "") -> list[str]:
    """Every dotted key of the config, sections included, in the models' order."""
    out = []
    for name, f in model.model_fields.items():
        out.append(prefix + name)
        sub = _model_of(f.annotation)
        if sub is not None:
            out += config_keys(sub, f"{prefix}{name}.")
    return out


def suggest_key(key: str) -> str | None:
    """The nearest known key to the unknown dotted `key`: a sibling with a close name, else keys elsewhere whose
    last part is close (`num_envs` -> `ppo.num_envs`)."""
    parts = key.split(".")
    model = Config
    for p in parts[:-1]:
        model = _model_of(model.model_fields[p].annotation) if model is not None and p in model.model_fields else None
    name = parts[-1]
    if model is not None:
        near = difflib.get_close_matches(name, list(model.model_fields), n=1, cutoff=0.6)
        if near:
            return ".".join([*parts[:-1], near[0]])
    by_last: dict[str, list[str]] = {}
    for k in config_keys():
        by_last.setdefault(k.rsplit(".", 1)[-1], []).append(k)
    near = difflib.get_close_matches(name, list(by_last), n=1, cutoff=0.75)
    return " or ".join(by_last[near[0]]) if near else None


def _problems(err: ValidationError) -> list[str]:
    """Every problem of a validation, one line each, one per key (a union's members' complaints are one)."""
    lines, seen = [], set()
    for e in err.errors():
        path = _field_path(e["loc"])
        if e["type"] == "extra_forbidden":
            path = [str(p) for p in e["loc"]]
        field = ".".join(path) or "config"
        if field in seen:
            continue
        seen.add(field)
        rest = [p for p in e["loc"][len(path):] if isinstance(p, int)]  # list indices: which element is wrong
        msg = e["msg"].removeprefix("Value error, ")  # pydantic's prefix for a validator's own message
        if e["type"] == "extra_forbidden":
            near = suggest_key(field)
            msg = "unknown key" + (f" (did you mean {near}?)" if near else "")
        elif e["type"] == "literal_error":
            msg = f"unknown value {e.get('input')!r}; expected {msg.removeprefix('Input should be ')}"
        elif rest:
            msg = f"element {rest[0]}: {msg}"
        named, _, text = msg.partition(": ")
        if field == "config" and text and named in config_keys():
            field, msg = named, text  # a whole-config rule that names the key at fault (Config's model validator)
        lines.append(f"{field}: {msg}")
    return lines


def _parse_value(text: str) -> Any:
    """`--set` values are YAML scalars: 1e-3, true, [1, 2], null."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _apply(data: dict, overrides: list[str]) -> list[str]:
    """Apply `--set` overrides to `data` in place; returns the problems of those that cannot be applied."""
    problems = []
    for item in overrides:
        if "=" not in item:
            problems.append(f"--set {item}: expected KEY=VALUE")
            continue
        key, value = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        node = data
        for p in parts[:-1]:
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                problems.append(f"{key}: {p} is not a section")
                break
            node = child
        else:
            node[parts[-1]] = _parse_value(value)
    return problems


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    problems = _apply(data, overrides)
    if problems:
        raise ConfigError("\n".join(problems))
    return data


def _validate(data: dict, problems: list[str] | None = None) -> Config:
    """`data` as a Config; every problem (`problems`, found before, first) raised at once."""
    problems = list(problems or [])
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        problems += _problems(err)
    if problems:
        raise ConfigError("\n".join(problems))
    return cfg


def from_dict(data: dict) -> Config:
    return _validate(data)


# --- configs written by earlier versions ------------------------------------------------------------------------
# A run's config is stored whole (every key, defaults filled in) in each of its checkpoints and in its config.yaml,
# and validated strictly when read back. A key renamed or reshaped later would make old runs unreadable, so every
# such change gets an entry here, in the order the changes were made, and configs read from a run (`from_stored`:
# rundir.read_config, the report's cache) pass through `migrate` before validation. An entry is
# (old dotted key, new dotted key) for a rename, or (old dotted key, function) where the function gets the old
# key's value and the config dict (the old key already removed) and writes the new form into the dict. An entry
# applies only where its old key is present, so it applies to every config of before the change whatever version
# wrote it, and never to one written after: an old key's name may not be used again for another key.
# Keys that are only *added* need no entry when their default keeps what earlier runs did (their configs lack the
# key and get the default); a new key whose default would change an old run's results needs an entry
# (None, function): called on every config, it writes the old behaviour's value where the key is missing (configs
# written since have the key). A changed default needs nothing: the old value is stored.
Migration = tuple[typing.Optional[str], typing.Union[str, typing.Callable[[Any, dict], None]]]
MIGRATIONS: list[Migration] = []


def _pop(data: dict, key: str) -> tuple[bool, Any]:
    """Remove the dotted `key` from the nested `data`: (whether it was there, its value)."""
    *parents, last = key.split(".")
    node = data
    for p in parents:
        node = node.get(p) if isinstance(node, dict) else None
    if not isinstance(node, dict) or last not in node:
        return False, None
    return True, node.pop(last)


def _has(data: dict, key: str) -> bool:
    node: Any = data
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def migrate(data: dict) -> dict:
    """A copy of the config dict `data`, written by any earlier evoctl, in today's keys (MIGRATIONS, in order).
    A config holding both a renamed key and its new name is an error (ConfigError naming both)."""
    out = copy.deepcopy(data)  # the caller's dict stays as it was
    for old, new in MIGRATIONS:
        if old is None:
            new(None, out)
            continue
        found, value = _pop(out, old)
        if not found:
            continue
        if isinstance(new, str):
            if _has(out, new):
                raise ConfigError(f"{old}: renamed to {new}, and the config has both")
            *parents, last = new.split(".")
            node = out
            for p in parents:
                node = node.setdefault(p, {})
            node[last] = value
        else:
            new(value, out)
    return out


def from_stored(data: dict) -> Config:
    """A config read from a run (a checkpoint's metadata, a run's config.yaml), written by this or any earlier
    evoctl: migrated (`migrate`), then validated like any other."""
    return _validate(migrate(data))


def with_overrides(cfg: Config, overrides: list[str]) -> Config:
    """`cfg` with `--set`-style overrides applied, validated as a whole."""
    if not overrides:
        return cfg
    data = cfg.model_dump(mode="json")
    return _validate(data, _apply(data, overrides))


def with_settings(cfg: Config, overrides: list[str]) -> Config:
    """`cfg` with `--set` overrides of keys that cannot change results (RESULT_FREE), for a run that continues
    (`evoctl resume --set`); any other key is refused, one line each."""
    new = with_overrides(cfg, overrides)  # unknown keys and bad values first, all at once
    refused = [k for k in (item.split("=", 1)[0].strip() for item in overrides) if not result_free(k)]
    if refused:
        allowed = result_free_text()
        raise ConfigError("\n".join(f"{k}: cannot change when a run continues: it changes the results (only "
                                     f"{allowed} can; train a new run for another {k})" for k in refused))
    return new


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
    problems = _apply(data, overrides or [])
    if seed is not None:
        data["seed"] = seed
    return _validate(data, problems)
