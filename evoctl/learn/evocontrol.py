"""Algorithm 2 (EvoControl training) as a resumable state machine over one explicit state.

One run is K sections. Section k (0-based):
  1. PPO phase: N = total_steps // (num_envs * num_steps * K) PPO updates of rho (12 at the paper's sizes), with
     beta = alpha_k * beta_PD + (1 - alpha_k) * beta_NN frozen.
  2. ES phase: `generations` PGPE generations of beta_NN with rho frozen and acting with its mode; a member's
     fitness is its mean return over `rollouts` episodes (the same episode keys for every member of a generation:
     common random numbers, and a member's fitness is a pure function of (run key, section, generation, index)).
  3. beta_NN takes the parameters `es.pick` names (`best`: the best member of this section's generations,
     Algorithm 2 line 19; `center`: the PGPE centre), then alpha <- 1 - (k + 1) / K (`es.anneal: linear`) or stays 0
     (`none`, the J.4 ablation).

At alpha = 1 (all of section 0 under linear annealing) fitness cannot depend on beta_NN: every member scores the
same, and a rank-based update would follow index-order ties — a random walk of the centre. Those generations are
therefore skipped (counted in the metrics as skipped), which is also 1/K of the ES compute saved.

The final controller is the one Algorithm 2 line 21 builds in the last section: beta_NN with that section's alpha
(1/K under linear annealing, 0 under none); `final_alpha` returns it.

Every transition is a pure function of the state, so a run checkpointed between any two units and resumed gives
the same bits. The non-EvoControl methods use the same machine with one PPO-only section (`random`: none at all).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from evoctl.control.bilevel import BetaParams, BiLevel, HighLevelEnv
from evoctl.control.methods import build_bilevel
from evoctl.learn import pgpe, ppo
from evoctl.learn.aot import LOWERING, BackgroundCompiled, Composed, Once

PPO_PHASE, ES_PHASE, DONE = 0, 1, 2
PHASE_NAMES = {PPO_PHASE: "ppo", ES_PHASE: "es", DONE: "done"}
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


@dataclass(frozen=True)
class EvoControl:
    cfg: object  # evoctl.config.Config
    bilevel: BiLevel

    @classmethod
    def from_config(cls, cfg) -> "EvoControl":
        """One instance per distinct config in a process, so its compiled units are shared (a resumed run, a
        worker handling many generations and the tests all reuse what was compiled once)."""
        return _from_config_json(cfg.to_json())

    # --- sizes and schedule -----------------------------------------------------------------------------------
    @property
    def is_evocontrol(self) -> bool:
        return self.cfg.method == "evocontrol"

    @property
    def sections(self) -> int:
        return self.cfg.es.sections if self.is_evocontrol else 1

    @property
    def updates_per_section(self) -> int:
        if self.cfg.method == "random":
            return 0
        p = self.cfg.ppo
        n = p.total_steps // (p.num_envs * p.num_steps * self.sections)
        return max(n, 1)

    @property
    def generations(self) -> int:
        return self.cfg.es.generations if self.is_evocontrol else 0

    def alpha_for_section(self, k) -> jax.Array:
        """alpha_k = 1 - k / K (linear), 0 (none), 1 for the fixed controllers (no network)."""
        if not self.is_evocontrol:
            return jnp.ones((), jnp.float32)
        if self.cfg.es.anneal == "none":
            return jnp.zeros((), jnp.float32)
        return (1.0 - jnp.asarray(k, jnp.float32) / self.sections).astype(jnp.float32)

    def final_alpha(self) -> float:
        return float(self.alpha_for_section(self.sections - 1))

    @cached_property
    def pgpe_cfg(self) -> pgpe.PGPEConfig:
        e = self.cfg.es
        return pgpe.PGPEConfig(e.pop_size, e.center_lr, e.std_lr, e.init_std, e.std_max_change)

    @cached_property
    def ppo(self) -> ppo.PPO:
        return ppo.make_ppo(self.cfg.ppo, HighLevelEnv(self.bilevel))

    @property
    def num_params(self) -> int:
        return self.bilevel.beta.num_params if self.bilevel.beta is not None else 0

    # --- state --------------------------------------------------------------------------------------------------
    def init(self) -> EvoState:
        """The initial state, built by one compiled call. Every state leaf is then always the output of a jitted
        unit, so each unit compiles exactly once (mixing eagerly made and jit-made arrays triggers recompiles)."""
        return self._init_jit()

    @cached_property
    def _init_jit(self) -> BackgroundCompiled:
        return self._unit("init", self._init)

    def _unit(self, name: str, fn: Callable) -> BackgroundCompiled:
        """A compiled unit whose lowered program is cached on disk under its name and this run's config."""
        return BackgroundCompiled(jax.jit(fn), name, self._program_key, self._state_treedef)

    def _program_key(self) -> str:
        # Everything traced into the units: the config (its service, checkpoint and eval settings are not traced, so
        # a run resumed with other workers or checkpoint settings finds its programs), from which `build_bilevel`
        # makes the controller, and the controller's knobs outside the config (its class and unroll, for profiling).
        data = self.cfg.model_dump(mode="json")
        for untraced in ("service", "checkpoint", "eval"):
            data.pop(untraced)
        bl = self.bilevel
        data["bilevel"] = f"{type(bl).__module__}.{type(bl).__qualname__} unroll={bl.unroll}"
        return json.dumps(data, sort_keys=True)

    @cached_property
    def state_shapes(self) -> Callable:
        """`state_shapes()`: the state's structure, shapes and dtypes (tracing the initial state once per process,
        whichever thread asks first)."""
        return Once(lambda: jax.eval_shape(self._init))

    def _state_treedef(self):
        return jax.tree_util.tree_structure(self.state_shapes())

    def compile_in_background(self, init: bool = True, ppo: bool = True, evaluate: bool = True) -> None:
        """Start compiling this process's units in background threads (evoctl.learn.aot), for the shapes the run
        uses: the initial state (`init`: not for a resumed run), the PPO update (`ppo`: not when a Ray learner runs
        it), the ES evaluation of a chunk (`evaluate`: not when Ray workers do) and PGPE's tell. The training loop then
        finds each unit compiled, or waits for it; the ES units compile while the PPO phase runs."""
        units = (self._init_jit, self._ppo_update, self._ppo_starts, self._ppo_step, self._evaluate_chunk, self._tell,
                 self.ppo, self.pgpe_cfg, self.state_shapes)
        del units  # built here, in this thread: cached_property is not thread-safe
        state = self.state_shapes  # traced where a unit's program is not cached, and for the initial state's structure
        started = self._background_compiles
        # In the order the loop needs them: lowering is serial (aot.LOWERING), XLA's compiles overlap. (The PPO update
        # first, whose compile is a cold start's longest, was tried: on 2 CPU cores the first update came 8 s later.)
        if init:
            started.append(self._init_jit.compile_in_background(lambda: ()))
            started.append(LOWERING.submit(state))  # the initial state's structure (also when its program is stored)
        if ppo and self.updates_per_section > 0:
            started.extend(self._ppo_update.compile_in_background(lambda: (state(),)))
        if self.is_evocontrol and self.generations > 0:
            if evaluate:
                def chunk_args():
                    x = jax.eval_shape(self._es_arrays, state())
                    indices = jax.ShapeDtypeStruct((self.chunk_size,), jnp.int32)
                    return x["center"], x["std"], x["gen_key"], indices, x["rho_params"], x["alpha"]

                started.append(self._evaluate_chunk.compile_in_background(chunk_args))
            fitness = jax.ShapeDtypeStruct((self.cfg.es.pop_size,), jnp.float32)
            started.append(self._tell.compile_in_background(lambda: (state(), fitness)))

    def wait_for_compiles(self) -> None:
        """Let every background compile finish. A process must not exit while XLA compiles in a thread (it aborts),
        and a run can end, or stop, without calling some unit it compiled (a run resumed in its last ES phase never
        runs PPO). Errors are not raised here: a unit that is called raises its own."""
        for future in self._background_compiles:
            future.exception()

    @cached_property
    def _background_compiles(self) -> list:
        return []

    def _init(self) -> EvoState:
        run_key = jax.random.PRNGKey(self.cfg.seed)
        if self.bilevel.beta is not None:
            flat = self.bilevel.beta.init_flat(jax.random.fold_in(run_key, 2))
        else:
            flat = jnp.zeros((0,), jnp.float32)
        alpha = self.alpha_for_section(0)
        ppo_state = self.ppo.init(jax.random.fold_in(run_key, 1), BetaParams(flat, alpha))
        phase = PPO_PHASE if self.updates_per_section > 0 else DONE
        return EvoState(
            section=jnp.zeros((), jnp.int32),
            phase=jnp.asarray(phase, jnp.int32),
            step=jnp.zeros((), jnp.int32),
            alpha=alpha,
            beta_flat=flat,
            section_best=flat,
            section_best_fitness=jnp.asarray(-jnp.inf, jnp.float32),
            ppo=ppo_state,
            pgpe=pgpe.init(flat, self.pgpe_cfg),
            run_key=run_key,
        )

    def beta(self, state: EvoState) -> BetaParams:
        return BetaParams(state.beta_flat, state.alpha)

    @staticmethod
    def counters(state: EvoState) -> tuple[int, int, int]:
        """(section, phase, step) as Python ints, in one transfer from the device (each separate read of a device
        scalar is a round trip: about 1 ms on a GPU)."""
        section, phase, step = jax.device_get((state.section, state.phase, state.step))
        return int(section), int(phase), int(step)

    def progress(self, state: EvoState) -> dict:
        """Plain-Python progress (for checkpoints' metadata, logs and the progress bar); `state` on the device or
        on the host."""
        return self.progress_with(state, None)[0]

    def progress_with(self, state: EvoState, also):
        """(`progress(state)`, a host copy of the pytree `also`) from one transfer, not two round trips."""
        counters = (state.section, state.phase, state.step, state.alpha)
        (section, phase, step, alpha), also = jax.device_get((counters, also))
        section, phase, step = int(section), int(phase), int(step)
        return {
            "section": section,
            "phase": PHASE_NAMES[phase],
            "step": step,
            "alpha": float(alpha),
            "units_done": self.units_done(section, phase, step),
            "units_total": self.units_total,
            "env_steps": self.env_steps(section, phase, step),
        }, also

    @property
    def units_per_section(self) -> int:
        return self.updates_per_section + self.generations

    @property
    def units_total(self) -> int:
        return self.sections * self.units_per_section

    def units_done(self, section: int, phase: int, step: int) -> int:
        if phase == DONE:
            return self.units_total
        return section * self.units_per_section + (self.updates_per_section if phase == ES_PHASE else 0) + step

    def env_steps(self, section: int, phase: int, step: int) -> int:
        """Low-level environment steps simulated so far (derived from progress, so it need not be stored)."""
        p, e = self.cfg.ppo, self.cfg.es
        per_update = p.num_envs * p.num_steps * self.bilevel.G
        per_generation = e.pop_size * e.rollouts * self.bilevel.episode_steps
        ppo_units = section * self.updates_per_section
        es_units = sum(self._evolves(k) for k in range(section)) * self.generations
        if phase == DONE:
            ppo_units, es_units = self.sections * self.updates_per_section, sum(
                self._evolves(k) for k in range(self.sections)
            ) * self.generations
        elif phase == PPO_PHASE:
            ppo_units += step
        else:
            ppo_units += self.updates_per_section
            es_units += step if self._evolves(section) else 0
        return ppo_units * per_update + es_units * per_generation

    def _evolves(self, section: int) -> bool:
        return self.is_evocontrol and self._section_alphas[section] < 1.0

    @cached_property
    def _section_alphas(self) -> tuple[float, ...]:
        """alpha of every section, on the host (progress reads them every unit)."""
        alphas = np.broadcast_to(np.asarray(self.alpha_for_section(np.arange(self.sections))), (self.sections,))
        return tuple(float(a) for a in alphas)

    # --- the compiled units -------------------------------------------------------------------------------------
    @cached_property
    def _ppo_update(self) -> Composed:
        """One PPO update: `(state) -> (state, metrics)`, in two programs (the episode starts, then the update)."""
        return Composed(self._ppo_starts, self._ppo_step)

    @cached_property
    def _ppo_starts(self) -> BackgroundCompiled:
        def starts(state: EvoState):
            return tuple(jax.tree_util.tree_leaves(self.ppo.episode_starts(state.ppo)))  # flat: a describable output

        return self._unit("ppo_episode_starts", starts)

    @cached_property
    def _ppo_step(self) -> BackgroundCompiled:
        def update(state: EvoState, starts: tuple):
            # The starts have the structure of an env's episode carry, stacked over steps and envs.
            starts = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(state.ppo.env_state.carry), starts)
            new_ppo, metrics = self.ppo.update(state.ppo, self.beta(state), starts)
            return state.replace(ppo=new_ppo, step=state.step + 1), metrics

        return self._unit("ppo_update", update)

    @cached_property
    def _tell(self) -> Callable:
        cfg = self.pgpe_cfg

        def tell(state: EvoState, fitness: jax.Array):
            key = self.gen_key(state)
            new_pgpe, metrics = pgpe.tell(state.pgpe, key, fitness, cfg)
            safe = jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)
            i = jnp.argmax(safe)
            member = pgpe.member_params(state.pgpe.center, state.pgpe.std, key, i[None], cfg.pop_size)[0]
            better = safe[i] > state.section_best_fitness
            state = state.replace(
                pgpe=new_pgpe,
                step=state.step + 1,
                section_best=jnp.where(better, member, state.section_best),
                section_best_fitness=jnp.where(better, safe[i], state.section_best_fitness),
            )
            return state, metrics

        return self._unit("tell", tell)

    def gen_key(self, state: EvoState) -> jax.Array:
        return pgpe.generation_key(jax.random.fold_in(state.run_key, 3), state.section, state.step)

    def episode_keys(self, gen_key: jax.Array) -> jax.Array:
        return jax.random.split(jax.random.fold_in(gen_key, _EPISODE_SALT), self.cfg.es.rollouts)

    # --- population evaluation: the part the Ray workers run ----------------------------------------------------
    @cached_property
    def _evaluate_chunk(self) -> Callable:
        """Fitness of `chunk` members: a vmap over members of a vmap over episodes of one whole-episode scan."""
        bl, policy = self.bilevel, self.ppo.policy(deterministic=True)
        cfg = self.pgpe_cfg

        def member_fitness(flat, episode_keys, rho_params, alpha):
            beta = BetaParams(flat, alpha)
            returns = jax.vmap(lambda k: bl.episode_return(k, policy, rho_params, beta))(episode_keys)
            return jnp.mean(returns)

        def chunk_fitness(center, std, gen_key, indices, rho_params, alpha):
            members = pgpe.member_params(center, std, gen_key, indices, cfg.pop_size)
            keys = self.episode_keys(gen_key)
            return jax.vmap(member_fitness, in_axes=(0, None, None, None))(members, keys, rho_params, alpha)

        return self._unit("evaluate_chunk", chunk_fitness)

    @property
    def chunk_size(self) -> int:
        return min(self.cfg.es.chunk, self.cfg.es.pop_size)

    def _es_arrays(self, state: EvoState) -> dict:
        return {
            "center": state.pgpe.center,
            "std": state.pgpe.std,
            "gen_key": self.gen_key(state),
            "rho_params": self.ppo.policy_params(state.ppo),
            "alpha": state.alpha,
        }

    def es_inputs(self, state: EvoState) -> dict:
        """Everything a worker needs to evaluate any slice of this generation (numpy: cheap to ship)."""
        return jax.device_get(self._es_arrays(state))

    def evaluate_slice(self, inputs: dict, start: int, count: int) -> np.ndarray:
        """Fitness of members [start, start + count). Members are evaluated in fixed-size chunks (the last one
        padded) so a member's arithmetic never depends on which slice it came in: results are bitwise the same
        however the population is split."""
        chunks = jax.device_get(self._chunk_fitness(inputs, start, count))  # one read for all the chunks
        return np.concatenate(chunks) if chunks else np.zeros((0,), np.float32)

    def _chunk_fitness(self, inputs: dict, start: int, count: int) -> list[jax.Array]:
        """Members [start, start + count)'s fitness, on the device, a list of one array per chunk."""
        chunk = self.chunk_size
        out = []
        for lo in range(start, start + count, chunk):
            n = min(chunk, start + count - lo)
            idx = np.arange(lo, lo + chunk, dtype=np.int32)
            idx[n:] = lo  # padding: recompute a real member, then drop it
            fit = self._evaluate_chunk(
                inputs["center"], inputs["std"], inputs["gen_key"], idx, inputs["rho_params"], inputs["alpha"]
            )
            out.append(fit if n == chunk else fit[:n])
        return out

    def _population_fitness(self, inputs: dict) -> jax.Array:
        """The whole generation's fitness, left on the device."""
        chunks = self._chunk_fitness(inputs, 0, self.cfg.es.pop_size)
        return chunks[0] if len(chunks) == 1 else jnp.concatenate(chunks)

    # --- stepping the machine -----------------------------------------------------------------------------------
    def advance(
        self,
        state: EvoState,
        evaluate: Callable[[dict], np.ndarray] | None = None,
        ppo_update: Callable[[EvoState], tuple] | None = None,
        counters: tuple[int, int, int] | None = None,
    ):
        """Run one unit of work: a PPO update, an ES generation, or a section end.

        `evaluate(inputs) -> fitness (pop_size,)` evaluates a generation; by default in-process. `ppo_update(state)
        -> (state, metrics)` stands in for `_ppo_update` (the Ray learner runs that same function). Returns
        (state, kind, metrics) with kind "ppo", "es" or "section". `counters`: the state's (section, phase, step),
        where the caller has them already (a device read fewer).
        """
        section, phase, step = counters if counters is not None else self.counters(state)
        if phase == DONE:
            return state, "done", {}
        if phase == PPO_PHASE:
            if step < self.updates_per_section:
                state, metrics = (ppo_update or self._ppo_update)(state)
                return state, "ppo", metrics
            return self._to_es_jit(state), "phase", {}
        # ES phase
        if step < self.generations and self._evolves(section):
            if evaluate is None:  # in-process: the inputs and the fitness stay on the device (no round trip)
                fitness = self._population_fitness(self._es_arrays(state))
            else:
                fitness = evaluate(self.es_inputs(state))
            state, metrics = self._tell(state, jnp.asarray(fitness, jnp.float32))
            return state, "es", metrics
        return self._end_section(state, section), "section", {"section_best_fitness": state.section_best_fitness}

    @cached_property
    def _to_es_jit(self) -> Callable:
        return jax.jit(lambda s: s.replace(phase=jnp.full((), ES_PHASE, jnp.int32), step=jnp.zeros((), jnp.int32)))

    def _end_section(self, state: EvoState, section: int) -> EvoState:
        evolved = self._evolves(section) and self.generations > 0
        done = section + 1 >= self.sections
        return self._end_section_jit(state, evolved, done)

    @cached_property
    def _end_section_jit(self) -> Callable:
        def end(state: EvoState, evolved: bool, done: bool) -> EvoState:
            if evolved:
                flat = state.section_best if self.cfg.es.pick == "best" else state.pgpe.center
            else:
                flat = state.beta_flat
            nxt = state.section + 1
            return state.replace(
                section=state.section if done else nxt,
                phase=jnp.full((), DONE if done else PPO_PHASE, jnp.int32),
                step=jnp.zeros((), jnp.int32),
                alpha=state.alpha if done else self.alpha_for_section(nxt),
                beta_flat=flat,
                section_best=flat,
                section_best_fitness=jnp.full((), -jnp.inf, jnp.float32),
            )

        return jax.jit(end, static_argnums=(1, 2))

    def run(self, state: EvoState | None = None, evaluate=None, on_unit=None) -> EvoState:
        """The in-process executor: advance until done. `on_unit(state, kind, metrics)` sees every unit."""
        state = self.init() if state is None else state
        while self.counters(state)[1] != DONE:
            state, kind, metrics = self.advance(state, evaluate)
            if on_unit is not None:
                on_unit(state, kind, metrics)
        return state

    # --- the trained controller -------------------------------------------------------------------------------
    def final_beta(self, state: EvoState) -> BetaParams:
        return BetaParams(state.beta_flat, state.alpha)

    def policy(self, deterministic: bool = True):
        return ppo.random_policy if self.cfg.method == "random" else self.ppo.policy(deterministic)


@functools.lru_cache(maxsize=32)
def _from_config_json(cfg_json: str) -> EvoControl:
    from evoctl.config import from_dict

    cfg = from_dict(json.loads(cfg_json))
    return EvoControl(cfg, build_bilevel(cfg))
