"""Algorithm 2's sizes and alpha schedule for one config: how many sections, PPO updates and ES generations a
run has, and where a (section, phase, step) stands in it. Host arithmetic, except `alpha`, which is traceable.

Section k (0-based) is a PPO phase of `updates_per_section` updates, then the low level's phase (`ES_PHASE`): an
ES phase of `generations` generations or, under `low_level: ppo` (the J.1 ablation), `low_updates` PPO updates of
beta_NN at 500 Hz; alpha_k = 1 - k / K (`es.anneal: linear`) or 0 (`none`, the J.4 ablation). At alpha = 1 the
rollout cannot depend on beta_NN, so that phase's units are skipped (`evolves`). The PPO phase acts with alpha_k
too, or under `es.alpha_step: before_es` with alpha_{k-1}, the blend the last ES evolved beta_NN at (`next_alpha`).
The non-EvoControl methods have one PPO-only section (`random`: no update at all) and alpha = 1 (no network).

With `high_level: pgpe` (appendix J.8) a section's first phase is `rho_es.generations` PGPE generations of rho
instead of PPO updates (`updates_per_section` counts either: the high-level phase's units), and every method,
the baselines too, has `es.sections` sections, so rho gets K x rho_es.generations generations.

The low level's PPO gets J.1's budget, `low_ppo.total_steps` (default ppo.total_steps x G) low-level steps, spread
over the sections that train beta_NN: K - 1 under linear annealing (1M x 16 / (1024 x 10 x 7) = 223 updates a
section at the paper's sizes), K under none.

A baseline's PPO rho steps follow `budget` (appendix J.3, `rho_steps`): ppo.total_steps, or as many low-level
environment steps, in all or sequential, as an EvoControl run of `budget_pop_size` members (`budget_env_steps`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

PPO_PHASE, ES_PHASE, DONE = 0, 1, 2
PHASE_NAMES = {PPO_PHASE: "ppo", ES_PHASE: "es", DONE: "done"}
PHASE_OF_NAME = {name: phase for phase, name in PHASE_NAMES.items()}


@dataclass(frozen=True)
class Schedule:
    evocontrol: bool
    sections: int  # K
    updates_per_section: int
    generations: int  # per section
    linear_anneal: bool
    steps_per_update: int  # low-level env steps one PPO update simulates
    steps_per_generation: int  # low-level env steps one ES generation simulates
    low_updates: int = 0  # per section: PPO updates of beta_NN (low_level: ppo; generations is 0 then)
    steps_per_low_update: int = 0  # low-level env steps one of those updates simulates
    alpha_before_es: bool = False  # es.alpha_step: before_es (section k's PPO keeps alpha_{k-1})

    @classmethod
    def from_config(cls, cfg, G: int, episode_steps: int) -> "Schedule":
        """`G`: low-level steps per rho step of this method (1 for torque_hf)."""
        p, e = cfg.ppo, cfg.es
        evocontrol = cfg.method == "evocontrol"
        low_ppo = evocontrol and cfg.low_level == "ppo"
        if cfg.high_level == "pgpe":
            r = cfg.rho_es
            sections, updates, steps_per_update = e.sections, r.generations, r.pop_size * r.rollouts * episode_steps
        else:
            sections = e.sections if evocontrol else 1
            total = rho_steps(cfg, G, episode_steps)
            updates = 0 if cfg.method == "random" else max(total // (p.num_envs * p.num_steps * sections), 1)
            steps_per_update = p.num_envs * p.num_steps * G
        lp = cfg.low_ppo
        low_batch = lp.num_envs * lp.num_steps
        trained = sections - 1 if e.anneal == "linear" else sections  # sections at alpha < 1
        low_total = lp.total_steps if lp.total_steps is not None else p.total_steps * G
        return cls(
            evocontrol=evocontrol,
            sections=sections,
            updates_per_section=updates,
            generations=e.generations if evocontrol and not low_ppo else 0,
            linear_anneal=e.anneal == "linear",
            steps_per_update=steps_per_update,
            steps_per_generation=e.pop_size * e.rollouts * episode_steps,
            low_updates=max(low_total // (low_batch * max(trained, 1)), 1) if low_ppo else 0,
            steps_per_low_update=low_batch,
            alpha_before_es=e.alpha_step == "before_es",
        )

    @property
    def low_ppo(self) -> bool:
        """Whether beta_NN is trained by PPO (the J.1 ablation) rather than PGPE."""
        return self.low_updates > 0

    @property
    def low_units(self) -> int:
        """Units of a section's low-level phase: ES generations, or beta_NN's PPO updates."""
        return self.generations + self.low_updates

    @property
    def steps_per_low_unit(self) -> int:
        return self.steps_per_low_update if self.low_ppo else self.steps_per_generation

    def alpha(self, k) -> jax.Array:
        """alpha_k as float32 (k an int or a traced int: the same arithmetic either way, so the same bits)."""
        if not self.evocontrol:
            return jnp.ones((), jnp.float32)
        if not self.linear_anneal:
            return jnp.zeros((), jnp.float32)
        return (1.0 - jnp.asarray(k, jnp.float32) / self.sections).astype(jnp.float32)

    def next_alpha(self, k) -> jax.Array:
        """alpha after section k, which section k + 1's PPO acts with: alpha_{k+1}, or under `es.alpha_step:
        before_es` alpha_k (the blend section k's ES evolved beta_NN at; the next ES steps it to alpha_{k+1})."""
        return self.alpha(k) if self.alpha_before_es else self.alpha(k + 1)

    @functools.cached_property
    def alphas(self) -> tuple[float, ...]:
        """alpha of every section, on the host (computed once: the loop's progress reads it every unit)."""
        return tuple(float(a) for a in np.broadcast_to(np.asarray(self.alpha(np.arange(self.sections))),
                                                       (self.sections,)))

    @property
    def final_alpha(self) -> float:
        """The alpha of the controller a run ends with (Algorithm 2 line 21 in the last section)."""
        return self.alphas[-1]

    def evolves(self, section: int) -> bool:
        """Whether section `section`'s low-level phase runs its units (alpha < 1: beta_NN matters)."""
        return self.evocontrol and self.low_units > 0 and self.alphas[section] < 1.0

    @property
    def units_per_section(self) -> int:
        return self.updates_per_section + self.low_units

    @property
    def units_total(self) -> int:
        return self.sections * self.units_per_section

    def units_done(self, section: int, phase: int, step: int) -> int:
        if phase == DONE:
            return self.units_total
        return section * self.units_per_section + (self.updates_per_section if phase == ES_PHASE else 0) + step

    def env_steps_split(self, section: int, phase: int, step: int) -> tuple[int, int]:
        """Low-level environment steps simulated up to (section, phase, step) by rho's PPO updates and by the low
        level's units (ES generations, or beta_NN's PPO updates); skipped units simulate none."""
        if phase == DONE:
            section, phase, step = self.sections, PPO_PHASE, 0
        ppo_units = section * self.updates_per_section
        es_units = sum(self.evolves(k) for k in range(section)) * self.low_units
        if phase == PPO_PHASE:
            ppo_units += step
        else:
            ppo_units += self.updates_per_section
            es_units += step if self.evolves(section) else 0
        return ppo_units * self.steps_per_update, es_units * self.steps_per_low_unit

    def env_steps(self, section: int, phase: int, step: int) -> int:
        """Low-level environment steps simulated up to (section, phase, step)."""
        return sum(self.env_steps_split(section, phase, step))

    @property
    def env_steps_total(self) -> int:
        """Low-level environment steps of the whole run."""
        return self.env_steps(self.sections, DONE, 0)

    @property
    def updates_total(self) -> int:
        return self.sections * self.updates_per_section

    def ppo_updates_done(self, section: int, phase: int, step: int) -> int:
        """PPO updates done up to (section, phase, step), over the whole run."""
        if phase == DONE:
            return self.updates_total
        return section * self.updates_per_section + (step if phase == PPO_PHASE else self.updates_per_section)

    def curve_point(self, every: int, section: int, phase: int, step: int) -> bool:
        """Whether the learning curve evaluates the state at (section, phase, step), `every` PPO updates apart
        (0: never): the start, every `every`-th update and the last, each section end that evolved beta_NN (beta
        changed while rho did not), and the end. Where two positions hold the same parameters (an update and the
        phase change after it) both are points and share one `units_done`: the loop evaluates that once."""
        if every <= 0:
            return False
        if phase == DONE:
            return True
        if phase == PPO_PHASE and step == 0:
            return section == 0 or self.evolves(section - 1)
        if phase == ES_PHASE and step > 0:
            return False
        updates = self.ppo_updates_done(section, phase, step)
        return updates % every == 0 or updates == self.updates_total

    def progress(self, section: int, phase: int, step: int, alpha: float) -> dict:
        """Plain-Python progress, for checkpoints' metadata, logs and the progress bar."""
        return {
            "section": section,
            "phase": PHASE_NAMES[phase],
            "step": step,
            "alpha": alpha,
            "units_done": self.units_done(section, phase, step),
            "units_total": self.units_total,
            "env_steps": self.env_steps(section, phase, step),
        }


# --- equal-compute budgets (appendix J.3) ----------------------------------------------------------------------
def budget_env_steps(cfg, episode_steps: int) -> int:
    """Low-level environment steps of the EvoControl run a baseline is matched to under `cfg.budget`: that run's
    rho steps (ppo.total_steps) at control.G low-level steps each, plus its ES steps. `low_level_steps` (J.3.1)
    counts every ES step, K x es.generations x budget_pop_size x es.rollouts x episode_steps; `sequential_steps`
    (J.3.2) only those one after another, K x es.generations x episode_steps (members and rollouts run in
    parallel). As the paper counts them, all K sections' generations count, although evoctl's EvoControl skips the
    alpha = 1 ones (`Schedule.evolves`), and PPO's steps count whole in both rules."""
    e = cfg.es
    es_steps = e.sections * e.generations * episode_steps
    if cfg.budget == "low_level_steps":
        es_steps *= cfg.budget_pop_size * e.rollouts
    return cfg.ppo.total_steps * cfg.control.G + es_steps


def rho_steps(cfg, G: int, episode_steps: int) -> int:
    """rho steps a PPO-trained run gets: ppo.total_steps, or under a J.3 budget the matched EvoControl run's
    low-level steps over this method's `G` low-level steps per rho step (rounded down)."""
    if cfg.budget == "rho_steps":
        return cfg.ppo.total_steps
    return budget_env_steps(cfg, episode_steps) // G


def first(x):
    """A counter as a Python number: the value itself, or a group of seeds' (in lockstep: the first seed's)."""
    return np.asarray(x).reshape(-1)[0].item()


def read_progress(schedule: Schedule, state, also=None):
    """(`schedule.progress` of `state`, a host copy of the pytree `also`) from one device transfer: each separate
    read of a device scalar is a round trip. `state` may be on the device or on the host, one seed's or a group's."""
    counters = (state.section, state.phase, state.step, state.alpha)
    (section, phase, step, alpha), also = jax.device_get((counters, also))
    return schedule.progress(int(first(section)), int(first(phase)), int(first(step)), float(first(alpha))), also
