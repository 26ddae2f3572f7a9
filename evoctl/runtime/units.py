"""EvoControl's pure functions (evoctl.learn.evocontrol) as the compiled units of one config.

A unit is one jitted call: the initial state, a PPO update (two programs: the episode starts, then the update),
a chunk of members' fitness, PGPE's tell, beta_NN's PPO update (`low_level: ppo`: one program), and the phase
changes. Each named unit's lowered program goes through the program cache (evoctl.runtime.programs) and can compile
in a background thread while earlier units run (evoctl.runtime.compile). One `Units` per distinct config in a
process (`units_for`): a resumed run, a worker handling many generations, evaluation and the tests all reuse what
was compiled once.

Two populations can be scored: beta_NN's (`BETA`, EvoControl's ES phase) and, with `high_level: pgpe`, rho's
(`RHO`, appendix J.8). Each has its inputs, its chunk unit and its tell; `slice_fitness` and `population_fitness`
take the population's name, so an executor farms either out the same way.

A config with `seeds` gets the units of all its seeds at once (evoctl.learn.seeds.SeedBatch): every state, input
and output then has a leading seed axis, and a fitness is (seeds, members).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np

from evoctl.config import without_result_free
from evoctl.learn.evocontrol import EvoControl, EvoState, evaluation_keys
from evoctl.learn.seeds import SeedBatch
from evoctl.runtime.compile import LOWERING, BackgroundCompiled, Chained, Composed, Once, WithArgs

BETA, RHO = "beta", "rho"  # the populations: beta_NN's (EvoControl's ES phase), rho's (high_level: pgpe)
# A chunk unit's arguments after the member indices, by population (`es_inputs` keys).
_CHUNK_ARGS = {BETA: ("rho_params", "alpha", "beta_norm"), RHO: ("rho_params", "beta_flat", "alpha", "beta_norm")}


def population_size(cfg, population: str = BETA) -> tuple[int, int]:
    """(pop_size, members per chunk) of `population` under `cfg`."""
    es = cfg.rho_es if population == RHO else cfg.es
    return es.pop_size, min(es.chunk, es.pop_size)


def populations(cfg) -> tuple[str, ...]:
    """The populations a run of `cfg` scores (beta_NN's none under `low_level: ppo`: PPO trains it)."""
    beta = cfg.method == "evocontrol" and cfg.low_level == "pgpe"
    return ((RHO,) if cfg.high_level == "pgpe" else ()) + ((BETA,) if beta else ())


def program_key(ec: EvoControl, untraced: tuple[str, ...] = ()) -> str:
    """Everything traced into a config's programs: the config (its service, checkpoint and eval settings are not
    traced, so a run resumed with other workers or checkpoint settings finds its programs; nor are the config keys
    `untraced` names), from which `build_bilevel` makes the controller, and the controller's knobs outside the
    config (its class and unroll, for profiling)."""
    data = ec.cfg.model_dump(mode="json")
    for key in ("service", "checkpoint", "eval", *untraced):
        data.pop(key)
    # The training seeds are an input of the initial state's unit (`Units.init`), never a constant: only their count
    # shapes a program, so every seed of a config finds the programs the first one stored.
    data.pop("seed")
    if data.get("seeds") is not None:
        data["seeds"] = len(data["seeds"])
    bl = ec.bilevel
    data["bilevel"] = f"{type(bl).__module__}.{type(bl).__qualname__} unroll={bl.unroll}"
    return json.dumps(data, sort_keys=True)


class Units:
    def __init__(self, ec: EvoControl):
        self.ec = ec
        self.seeds = None if ec.cfg.seeds is None else tuple(ec.cfg.seeds)
        algo = ec if self.seeds is None else SeedBatch(ec)  # the same transitions, one or many seeds
        # The training seed(s), the initial state's input: one program serves every seed (`program_key`).
        seeds = np.asarray(ec.cfg.seed if self.seeds is None else self.seeds, np.int32)
        self.state_shapes = Once(lambda: jax.eval_shape(algo.init, seeds))  # the state's structure, traced once
        # rho's units run on the state without beta_NN's PPO state (low_level: ppo): the PGPE run's programs
        initial = self._rho_unit("init", algo.init_rho)
        if ec.low is not None:
            initial = Chained(initial, self._unit("low_level_init", algo.add_low_level))
        self.init = WithArgs(initial, seeds)  # () -> the initial state
        self.ppo_episode_starts = self._rho_unit("ppo_episode_starts", algo.ppo_episode_starts)
        self.ppo_step = self._rho_unit("ppo_update", algo.ppo_update)
        self.ppo_update = _RhoOnly(Composed(self.ppo_episode_starts, self.ppo_step))  # (state) -> (state, metrics)
        self.low_level_update = self._unit("low_level_update", algo.low_level_update)  # beta_NN's (low_level: ppo)
        self.evaluate_chunk = self._unit("evaluate_chunk", algo.chunk_fitness)
        self.tell = self._unit("tell", algo.tell)
        self.start_es = jax.jit(algo.start_es)
        self.end_section = jax.jit(algo.end_section, static_argnums=(1, 2))
        self.generation_inputs = jax.jit(algo.es_inputs)  # on the device
        # The learning curve's evaluation (state, episode keys) -> returns: plain jit, as the keys' count is a
        # setting that cannot change results (eval.curve_episodes), not part of the program cache's key.
        self.curve_returns = BackgroundCompiled(jax.jit(algo.evaluation_returns))
        self._chunk_units, self._tells = {BETA: self.evaluate_chunk}, {BETA: self.tell}  # by population
        self._inputs = {BETA: self.generation_inputs}
        if ec.rho_by_pgpe:
            self.evaluate_rho_chunk = self._unit("evaluate_rho_chunk", algo.rho_chunk_fitness)
            self.rho_tell = self._unit("rho_tell", algo.rho_tell)
            self._chunk_units[RHO], self._tells[RHO] = self.evaluate_rho_chunk, self.rho_tell
            self._inputs[RHO] = jax.jit(algo.rho_es_inputs)
        self._background: list = []

    def fitness_shape(self, population: str = BETA) -> tuple[int, ...]:
        """A generation's fitness: (pop_size,), or (seeds, pop_size)."""
        pop = population_size(self.ec.cfg, population)[0]
        return (pop,) if self.seeds is None else (len(self.seeds), pop)

    def chunk_size(self, population: str = BETA) -> int:
        return population_size(self.ec.cfg, population)[1]

    def _unit(self, name: str, fn) -> BackgroundCompiled:
        """A compiled unit whose lowered program is cached on disk under its name and this config."""
        return BackgroundCompiled(jax.jit(fn), name, self.program_key, self._state_treedef)

    def _rho_unit(self, name: str, fn) -> BackgroundCompiled:
        """A unit of rho's that runs on the state without beta_NN's PPO state: cached under `rho_program_key`."""
        rho_state = lambda: jax.tree_util.tree_structure(self.state_shapes().replace(low_ppo=None))
        return BackgroundCompiled(jax.jit(fn), name, self.rho_program_key, rho_state)

    def program_key(self) -> str:
        return program_key(self.ec)

    def rho_program_key(self) -> str:
        """`program_key` of rho's units: they never see beta_NN's PPO (`_RhoOnly`, `init_rho`), so its settings are
        left out and a `low_level: ppo` run finds the PGPE run's programs of the same sizes."""
        data = json.loads(self.program_key())
        for low in ("low_level", "low_ppo"):
            data.pop(low)
        return json.dumps(data, sort_keys=True)

    def _state_treedef(self):
        return jax.tree_util.tree_structure(self.state_shapes())

    # --- compiling ahead of time ------------------------------------------------------------------------------
    def compile_in_background(self, init: bool = True, ppo: bool = True, evaluate: bool = True,
                              low: bool = True, curve_episodes: int = 0) -> None:
        """Start compiling, in background threads, the units a process will run: the initial state (`init`: not for
        a resumed run), the PPO update (`ppo`: not where a learner actor runs it), each population's chunk fitness
        (`evaluate`: not where ES workers run it) and PGPE tell, beta_NN's PPO update under `low_level: ppo` (`low`:
        not where a learner actor runs it), and the learning curve's evaluation of `curve_episodes` episodes (0:
        none). Each call then finds its unit compiled, or waits for it; the low level's units compile while the
        high-level phase runs."""
        schedule, state = self.ec.schedule, self.state_shapes
        started = self._background
        # In the order the loop needs them: lowering is serial (compile.LOWERING), XLA's compiles overlap.
        if init:
            compiles = self.init.compile_in_background(lambda: ())
            started.extend(compiles if isinstance(compiles, list) else [compiles])
            started.append(LOWERING.submit(state))  # the initial state's structure (also when its program is stored)
        if ppo and schedule.updates_per_section > 0 and not self.ec.rho_by_pgpe:
            started.extend(self.ppo_update.compile_in_background(lambda: (state(),)))
        if low and schedule.low_ppo:
            started.append(self.low_level_update.compile_in_background(lambda: (state(),)))
        for population in populations(self.ec.cfg):
            if evaluate:
                def chunk_args(population=population):
                    x = jax.eval_shape(self._inputs[population], state())
                    indices = jax.ShapeDtypeStruct((self.chunk_size(population),), jnp.int32)
                    return (x["center"], x["std"], x["gen_key"], indices, *(x[k] for k in _CHUNK_ARGS[population]))

                started.append(self._chunk_units[population].compile_in_background(chunk_args))
            fitness = jax.ShapeDtypeStruct(self.fitness_shape(population), jnp.float32)
            started.append(self._tells[population].compile_in_background(lambda fitness=fitness: (state(), fitness)))
        if curve_episodes > 0:
            keys = jax.eval_shape(lambda: evaluation_keys(0, curve_episodes))
            started.append(self.curve_returns.compile_in_background(lambda: (state(), keys)))

    def wait_for_compiles(self) -> None:
        """Let every background compile finish. A process must not exit while XLA compiles in a thread (it aborts),
        and a run can end, or stop, without calling some unit it compiled (a run resumed in its last ES phase never
        runs PPO). Errors are not raised here: a unit that is called raises its own."""
        for future in self._background:
            future.exception()

    # --- population fitness -------------------------------------------------------------------------------------
    def device_inputs(self, state: EvoState, population: str = BETA) -> dict:
        """This generation's inputs of `population` (`EvoControl.es_inputs` or `rho_es_inputs`), on the device."""
        return self._inputs[population](state)

    def es_inputs(self, state: EvoState, population: str = BETA) -> dict:
        """This generation's inputs of `population` on the host (numpy: cheap to ship to workers)."""
        return jax.device_get(self.device_inputs(state, population))

    def slice_fitness(self, inputs: dict, start: int, count: int, population: str = BETA) -> np.ndarray:
        """Fitness of members [start, start + count) (of every seed), on the host. Members go through in fixed-size
        chunks (the last one padded) so a member's arithmetic never depends on which slice it came in: results are
        bitwise the same however the population is split."""
        chunks = jax.device_get(self._chunk_fitness(inputs, start, count, population))  # one read for all chunks
        if chunks:
            return np.concatenate(chunks, axis=-1)
        return np.zeros(self.fitness_shape(population)[:-1] + (0,), np.float32)

    def population_fitness(self, inputs: dict, population: str = BETA) -> jax.Array:
        """The whole generation's fitness, left on the device."""
        chunks = self._chunk_fitness(inputs, 0, population_size(self.ec.cfg, population)[0], population)
        return chunks[0] if len(chunks) == 1 else jnp.concatenate(chunks, axis=-1)

    def _chunk_fitness(self, inputs: dict, start: int, count: int, population: str) -> list[jax.Array]:
        chunk, unit = self.chunk_size(population), self._chunk_units[population]
        rest = [inputs[k] for k in _CHUNK_ARGS[population]]
        out = []
        for lo in range(start, start + count, chunk):
            n = min(chunk, start + count - lo)
            idx = np.arange(lo, lo + chunk, dtype=np.int32)
            idx[n:] = lo  # padding: recompute a real member, then drop it
            fit = unit(inputs["center"], inputs["std"], inputs["gen_key"], idx, *rest)
            out.append(fit if n == chunk else fit[..., :n])
        return out


class _RhoOnly:
    """rho's PPO update run on the state without beta_NN's PPO state (`low_level: ppo`), which it neither reads nor
    changes: its program is then the PGPE run's of the same sizes, and JAX's compilation cache serves both."""

    def __init__(self, update: Composed):
        self.update = update

    def __call__(self, state: EvoState):
        new_state, metrics = self.update(state.replace(low_ppo=None))
        return new_state.replace(low_ppo=state.low_ppo), metrics

    def compile_in_background(self, abstract_args):
        return self.update.compile_in_background(lambda: tuple(a.replace(low_ppo=None) for a in abstract_args()))


_UNITS: OrderedDict[str, Units] = OrderedDict()
_UNITS_LOCK = threading.Lock()
_KEEP = 32  # configs whose units a process keeps (the least recently used go first)


def units_for(cfg) -> Units:
    """The process's compiled units of `cfg` (one per distinct config; built on first use). Configs that differ only
    in keys that cannot change results (`config.RESULT_FREE`: where the work runs, how often it is checkpointed)
    share them: a run continued with other workers or checkpoint settings compiles nothing again."""
    key = without_result_free(cfg).to_json()
    with _UNITS_LOCK:
        units = _UNITS.get(key)
        if units is None:
            units = _UNITS[key] = Units(EvoControl.from_config(cfg))
            while len(_UNITS) > _KEEP:
                _UNITS.popitem(last=False)
        _UNITS.move_to_end(key)
        return units
