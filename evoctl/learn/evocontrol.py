"""Algorithm 2 (EvoControl training) as pure functions over one explicit state, `EvoState`.

One run is K sections (evoctl.learn.schedule). Section k:
  1. PPO phase: `ppo_update` of rho, with beta = alpha_k * beta_PD + (1 - alpha_k) * beta_NN frozen (under
     `es.alpha_step: before_es`, alpha_{k-1}: the blend the last ES evolved beta_NN at; `start_es` steps it).
  2. ES phase: PGPE generations of beta_NN with rho frozen and acting with its mode. `chunk_fitness` scores
     members: a member's fitness is its mean return over `rollouts` episodes (the same episode keys for every
     member of a generation: common random numbers), a pure function of (run key, section, generation, index),
     so any slice of the population can be scored anywhere with the same bits; `tell` updates PGPE from the
     whole generation's fitness.
  3. `end_section`: beta_NN takes the parameters `es.pick` names (`best`: the best member of this section's
     generations, Algorithm 2 line 19; `center`: the PGPE centre), and alpha moves to what the next PPO acts with.

With `high_level: pgpe` (appendix J.8) the PPO phase is a high-level ES phase instead: `rho_es_inputs`,
`rho_chunk_fitness` and `rho_tell` are the same three steps for a population of rho's actor (evoctl.learn.rho_pgpe),
with beta frozen; rho acts with the PGPE centre (PPO's state keeps it as its parameters, so everything that reads
rho reads it there). The ES phase of beta_NN is unchanged.

Under `low_level: ppo` (the J.1 ablation, evoctl.learn.low_ppo) step 2 is instead `low_level_update`s: PPO
updates of beta_NN at 500 Hz with rho frozen (acting with its mode), on `low_ppo`, a PPO state of its own; step 3
gives beta_NN the actor's parameters. PGPE's state is then carried unused.

The final controller is the one Algorithm 2 line 21 builds in the last section: beta_NN with that section's alpha
(1/K under linear annealing, 0 under none), `final_beta`; or, as the algorithm's last line anneals it, alpha = 0.

Nothing here compiles, caches or reads the device: evoctl.runtime compiles these functions into units, and the
training loop (evoctl.training) decides which runs next from the state's counters. Every transition is a pure
function of the state, so a run checkpointed between any two units and resumed gives the same bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from evoctl.control.bilevel import BetaParams, BiLevel, HighLevelEnv
from evoctl.control.lowlevel import InputNorm
from evoctl.control.methods import build_bilevel
from evoctl.learn import pgpe, ppo, rho_pgpe
from evoctl.learn.low_ppo import LowLevelPPO
from evoctl.learn.schedule import DONE, ES_PHASE, PPO_PHASE, Schedule

_EPISODE_SALT = 0x7FFFFFFF  # fold-in index for episode keys, far above any member's noise index


@struct.dataclass
class EvoState:
    section: jax.Array  # int32, 0-based
    phase: jax.Array  # int32: PPO_PHASE, ES_PHASE or DONE
    step: jax.Array  # int32: PPO updates or ES generations done in the current phase
    alpha: jax.Array  # float32
    beta_flat: jax.Array  # (D,) beta_NN parameters the rollouts use
    section_best: jax.Array  # (D,) best member of this section's generations
    section_best_fitness: jax.Array  # float32, -inf before the first generation
    ppo: ppo.PPOState
    pgpe: pgpe.PGPEState
    run_key: jax.Array  # uint32[2]
    rho_pgpe: pgpe.PGPEState | None = None  # rho's PGPE (high_level: pgpe); None (no leaves) with PPO
    low_ppo: ppo.PPOState | None = None  # beta_NN's PPO (low_level: ppo); None (no leaves) under PGPE
    beta_norm: InputNorm | None = None  # beta_NN's input statistics (es.obs_norm); None (no leaves) without


@dataclass(frozen=True, eq=False)
class EvoControl:
    cfg: object  # evoctl.config.Config
    bilevel: BiLevel
    schedule: Schedule
    ppo: ppo.PPO
    pgpe_cfg: pgpe.PGPEConfig
    rho_pgpe_cfg: pgpe.PGPEConfig | None = None  # high_level: pgpe
    low: LowLevelPPO | None = None  # beta_NN's PPO, under low_level: ppo

    @classmethod
    def from_config(cls, cfg, bilevel: BiLevel | None = None) -> "EvoControl":
        """Builds the env and its controller (for a Brax env, seconds): evoctl.runtime.units_for keeps one per
        config in a process."""
        bl = build_bilevel(cfg) if bilevel is None else bilevel
        rho = ppo.PPO(cfg.ppo, HighLevelEnv(bl))
        schedule = Schedule.from_config(cfg, bl.G, bl.episode_steps)
        rho_cfg = pgpe.PGPEConfig.from_es(cfg.rho_es) if cfg.high_level == "pgpe" else None
        low = LowLevelPPO.build(cfg, bl, rho.policy(deterministic=True)) if schedule.low_ppo else None
        return cls(cfg, bl, schedule, rho, pgpe.PGPEConfig.from_es(cfg.es), rho_cfg, low)

    @property
    def rho_by_pgpe(self) -> bool:
        return self.rho_pgpe_cfg is not None

    @property
    def num_params(self) -> int:
        return self.bilevel.beta.num_params if self.bilevel.beta is not None else 0

    @property
    def chunk_size(self) -> int:
        """Members scored by one `chunk_fitness` call (a fixed shape: a member's bits never depend on the slice)."""
        return min(self.cfg.es.chunk, self.cfg.es.pop_size)

    # --- the state machine's transitions ----------------------------------------------------------------------
    def init(self, seed=None) -> EvoState:
        """The state before any unit, for training seed `seed` (default: the config's; a traced int is fine)."""
        state = self.init_rho(seed)
        return state if self.low is None else self.add_low_level(state)

    def init_rho(self, seed=None) -> EvoState:
        """`init` but beta_NN's PPO state (low_level: ppo; `add_low_level` adds it): the PGPE run's initial state."""
        run_key = jax.random.PRNGKey(self.cfg.seed if seed is None else seed)
        if self.bilevel.beta is not None:
            flat = self.bilevel.beta.init_flat(jax.random.fold_in(run_key, 2))
            if self.cfg.es.init_center == "zeros" and self.low is None:  # PPO's gradients need a random network
                flat = jnp.zeros_like(flat)
        else:
            flat = jnp.zeros((0,), jnp.float32)
        phase = PPO_PHASE if self.schedule.updates_per_section > 0 else DONE
        ppo_state, rho_state = self.ppo.init(jax.random.fold_in(run_key, 1)), None
        if self.rho_by_pgpe:
            ppo_state = ppo_state.replace(obs_norm=rho_pgpe.identity_normalizer(self.ppo.env.observation_size))
            rho_state = pgpe.init(rho_pgpe.actor_flat(ppo_state.params), self.rho_pgpe_cfg)
        return EvoState(
            section=jnp.zeros((), jnp.int32),
            phase=jnp.asarray(phase, jnp.int32),
            step=jnp.zeros((), jnp.int32),
            alpha=self.schedule.alpha(0),
            beta_flat=flat,
            section_best=flat,
            section_best_fitness=jnp.asarray(-jnp.inf, jnp.float32),
            ppo=ppo_state,
            pgpe=pgpe.init(flat, self.pgpe_cfg),
            run_key=run_key,
            rho_pgpe=rho_state,
            beta_norm=InputNorm.empty(self.bilevel.beta.input_size) if self.cfg.es.obs_norm != "none" else None,
        )

    def add_low_level(self, state: EvoState) -> EvoState:
        """`state` (from `init_rho`) with beta_NN's PPO state: its actor is the state's beta_NN, its envs reset with
        rho's initial policy."""
        key = jax.random.fold_in(state.run_key, 5)  # 4 is rho's PGPE generations' (high_level: pgpe)
        return state.replace(low_ppo=self.low.init(key, state.beta_flat, self._frozen_rho(state.ppo, state.alpha)))

    def ppo_episode_starts(self, state: EvoState) -> tuple:
        """Where each of PPO's envs goes on if its episode ends during the next update's rollout, as the flat
        leaves of the env's episode carry (a flat tuple: an output the program cache can describe). Computed apart
        from `ppo_update` because inside it the resets' compile is far costlier."""
        return tuple(jax.tree_util.tree_leaves(self.ppo.episode_starts(state.ppo)))

    def ppo_update(self, state: EvoState, starts: tuple):
        """One PPO update of rho with beta frozen: (state, metrics)."""
        starts = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(state.ppo.env_state.carry), starts)
        new_ppo, metrics = self.ppo.update(state.ppo, self.beta(state), starts)
        return state.replace(ppo=new_ppo, step=state.step + 1), metrics

    def _frozen_rho(self, rho: ppo.PPOState, alpha: jax.Array):
        """What beta_NN's PPO env takes as frozen data: rho's policy parameters and alpha."""
        return self.ppo.policy_params(rho), alpha

    def low_level_update(self, state: EvoState):
        """One PPO update of beta_NN with rho frozen (low_level: ppo): (state, metrics). Its episode starts are
        computed inside: unlike rho's update (a reset beside a nested scan), that compiles no slower than the update
        alone, and a separate program would compile as long again."""
        new_low, metrics = self.low.update(state.low_ppo, self._frozen_rho(state.ppo, state.alpha))
        return state.replace(low_ppo=new_low, step=state.step + 1), metrics

    def beta(self, state: EvoState, alpha: jax.Array | None = None) -> BetaParams:
        """The low-level controller of `state`: its beta_NN, blended by its alpha (or `alpha`)."""
        return BetaParams(state.beta_flat, state.alpha if alpha is None else alpha, state.beta_norm)

    def start_es(self, state: EvoState) -> EvoState:
        """The low level's phase begins, at the PPO phase's alpha, or under `es.alpha_step: before_es` at the
        section's alpha_k (its PPO phase kept alpha_{k-1}). Under `es.obs_norm: first_es` the first phase that
        evolves beta_NN first takes the statistics of its inputs (`input_statistics`)."""
        alpha = self.schedule.alpha(state.section) if self.schedule.alpha_before_es else state.alpha
        state = state.replace(phase=jnp.full((), ES_PHASE, jnp.int32), step=jnp.zeros((), jnp.int32), alpha=alpha)
        if state.beta_norm is not None:
            take = (state.beta_norm.count == 0) & (alpha < 1)  # at alpha = 1 the phase evolves nothing
            norm = jax.lax.cond(take, lambda: self.input_statistics(state), lambda: state.beta_norm)
            state = state.replace(beta_norm=norm)
        return state

    def input_statistics(self, state: EvoState) -> InputNorm:
        """Mean and variance of beta_NN's observation over the steps of the phase's first generation's episodes,
        under rho's mode and the PD law alone (alpha = 1): the states the controller visits before beta_NN acts,
        independent of beta_NN's parameters (EvoJAX updates its statistics every generation, which changes the
        function every parameter vector computes; these stay fixed for the run)."""
        bl, policy = self.bilevel, self.ppo.policy(deterministic=True)
        pd_only = BetaParams(state.beta_flat, jnp.ones((), jnp.float32))
        trace = jax.vmap(lambda k: bl.episode_trace(k, policy, self.ppo.policy_params(state.ppo), pd_only))(
            self.episode_keys(self.generation_key(state)))
        obs = trace["nn_obs"]
        return InputNorm.of(obs.reshape(-1, obs.shape[-1]), trace["active"].reshape(-1))

    def generation_key(self, state: EvoState) -> jax.Array:
        return pgpe.generation_key(jax.random.fold_in(state.run_key, 3), state.section, state.step)

    def episode_keys(self, gen_key: jax.Array) -> jax.Array:
        return jax.random.split(jax.random.fold_in(gen_key, _EPISODE_SALT), self.cfg.es.rollouts)

    def es_inputs(self, state: EvoState) -> dict:
        """Everything needed to score any member of this generation (`chunk_fitness`'s arguments but the indices)."""
        return {
            "center": state.pgpe.center,
            "std": state.pgpe.std,
            "gen_key": self.generation_key(state),
            "rho_params": self.ppo.policy_params(state.ppo),
            "alpha": state.alpha,
            "beta_norm": state.beta_norm,
        }

    def chunk_fitness(self, center, std, gen_key, indices, rho_params, alpha, beta_norm=None) -> jax.Array:
        """Fitness of members `indices`: a vmap over members of a vmap over episodes of one whole-episode scan."""
        bl, policy = self.bilevel, self.ppo.policy(deterministic=True)

        def member_fitness(flat, episode_keys):
            beta = BetaParams(flat, alpha, beta_norm)
            returns = jax.vmap(lambda k: bl.episode_return(k, policy, rho_params, beta))(episode_keys)
            return jnp.mean(returns)

        members = pgpe.member_params(center, std, gen_key, indices, self.pgpe_cfg.pop_size)
        return jax.vmap(member_fitness, in_axes=(0, None))(members, self.episode_keys(gen_key))

    def tell(self, state: EvoState, fitness: jax.Array):
        """PGPE's update from the generation's fitness (pop_size,), and the section's best member so far."""
        key = self.generation_key(state)
        new_pgpe, metrics = pgpe.tell(state.pgpe, key, fitness, self.pgpe_cfg)
        safe = jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)
        i = jnp.argmax(safe)
        member = pgpe.member_params(state.pgpe.center, state.pgpe.std, key, i[None], self.pgpe_cfg.pop_size)[0]
        better = safe[i] > state.section_best_fitness
        state = state.replace(
            pgpe=new_pgpe,
            step=state.step + 1,
            section_best=jnp.where(better, member, state.section_best),
            section_best_fitness=jnp.where(better, safe[i], state.section_best_fitness),
        )
        return state, metrics

    # --- rho by PGPE (high_level: pgpe) ------------------------------------------------------------------------
    def rho_generation_key(self, state: EvoState) -> jax.Array:
        return pgpe.generation_key(jax.random.fold_in(state.run_key, 4), state.section, state.step)

    def rho_es_inputs(self, state: EvoState) -> dict:
        """Everything needed to score any rho member of this generation (`rho_chunk_fitness`'s arguments but the
        indices)."""
        return {
            "center": state.rho_pgpe.center,
            "std": state.rho_pgpe.std,
            "gen_key": self.rho_generation_key(state),
            "rho_params": self.ppo.policy_params(state.ppo),
            "beta_flat": state.beta_flat,
            "alpha": state.alpha,
            "beta_norm": state.beta_norm,
        }

    def rho_chunk_fitness(self, center, std, gen_key, indices, rho_params, beta_flat, alpha,
                          beta_norm=None) -> jax.Array:
        keys = jax.random.split(jax.random.fold_in(gen_key, _EPISODE_SALT), self.cfg.rho_es.rollouts)
        return rho_pgpe.chunk_fitness(self.bilevel, self.ppo.policy(deterministic=True), self.rho_pgpe_cfg, center,
                                      std, gen_key, indices, rho_params, BetaParams(beta_flat, alpha, beta_norm),
                                      keys)

    def rho_tell(self, state: EvoState, fitness: jax.Array):
        """PGPE's update of rho from the generation's fitness (pop_size,); rho then acts with the new centre."""
        new_pgpe, metrics = pgpe.tell(state.rho_pgpe, self.rho_generation_key(state), fitness, self.rho_pgpe_cfg)
        params = rho_pgpe.with_actor(state.ppo.params, new_pgpe.center)
        return state.replace(rho_pgpe=new_pgpe, ppo=state.ppo.replace(params=params), step=state.step + 1), metrics

    def end_section(self, state: EvoState, evolved: bool, done: bool) -> EvoState:
        """beta_NN takes the section's pick (when it evolved), then the next section starts (or the run is done).
        `evolved` and `done` are host booleans (static under jit)."""
        if evolved and self.low is not None:
            flat = self.low.beta_flat(state.low_ppo)
        elif evolved:
            flat = state.section_best if self.cfg.es.pick == "best" else state.pgpe.center
        else:
            flat = state.beta_flat
        nxt = state.section + 1
        return state.replace(
            section=state.section if done else nxt,
            phase=jnp.full((), DONE if done else PPO_PHASE, jnp.int32),
            step=jnp.zeros((), jnp.int32),
            alpha=state.alpha if done else self.schedule.next_alpha(state.section),
            beta_flat=flat,
            section_best=flat,
            section_best_fitness=jnp.full((), -jnp.inf, jnp.float32),
        )

    # --- the trained controller -------------------------------------------------------------------------------
    def policy_and_params(self, state: EvoState):
        """rho as it is evaluated: its mode (the `random` baseline samples uniformly), and its parameters."""
        if self.cfg.method == "random":
            return ppo.random_policy, ppo.random_params(self.ppo.env.action_size)
        return self.ppo.policy(deterministic=True), self.ppo.policy_params(state.ppo)

    def evaluation_returns(self, state: EvoState, keys: jax.Array, final_alpha: str = "section") -> jax.Array:
        """Undiscounted returns of one episode per key (`evaluation_keys`) of the controller `state` acts with
        (`final_beta`): the appendix H protocol's episodes, and the learning curve's during training. Reads the
        state only: its randomness is the keys'."""
        policy, params = self.policy_and_params(state)
        beta = self.final_beta(state, final_alpha)
        return jax.vmap(lambda k: self.bilevel.episode_return(k, policy, params, beta))(keys)

    def final_beta(self, state: EvoState, final_alpha: str = "section") -> BetaParams:
        """The low-level controller `state` acts with: beta_NN blended with the PD law by the state's alpha
        (`section`: the last section's, which beta_NN was evolved at) or, for EvoControl, by 0 (`zero`: Algorithm 2's
        final alpha <- 1 - K/K, beta_NN alone)."""
        if final_alpha == "zero" and self.schedule.evocontrol:
            return self.beta(state, jnp.zeros_like(state.alpha))
        return self.beta(state)


def evaluation_keys(seed: int, episodes: int) -> jax.Array:
    """The evaluation episodes' keys: from `eval.seed` alone, never a training seed, so every run is scored on the
    same episodes."""
    return jax.random.split(jax.random.PRNGKey(seed), episodes)
