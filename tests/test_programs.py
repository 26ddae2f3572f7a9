"""Lowered programs on disk: a warm process runs the stored program without tracing, with the same bits; a damaged
or mismatched file is never used."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cache_lookups import every_compile_kept, persistent_cache_lookups
from flax import struct

from evoctl.runtime import compile as aot, programs
from evoctl.runtime.compile import BackgroundCompiled
from evoctl.runtime.programs import ProgramCache


@struct.dataclass
class Counter:
    x: jax.Array
    n: jax.Array


@pytest.fixture
def cache(tmp_path, monkeypatch):
    store = ProgramCache(tmp_path / "programs")
    monkeypatch.setattr(ProgramCache, "default", classmethod(lambda cls: store))
    return store


def same_bits(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
    )


def make_unit(traces, key="k"):
    def step(state, scale):
        traces.append("step")
        x = jnp.sin(state.x) * scale
        return state.replace(x=x, n=state.n + 1), {"norm": jnp.linalg.norm(x), "first": x[0]}

    return BackgroundCompiled(jax.jit(step), "step", lambda: key)


STATE = Counter(jnp.linspace(0.0, 1.0, 5, dtype=jnp.float32), jnp.int32(0))


def test_a_stored_program_runs_in_a_new_process_without_tracing(cache):
    traces = []
    reference = jax.jit(make_unit([]).jitted.__wrapped__)(STATE, 2.0)
    first = make_unit(traces)(STATE, 2.0)
    assert traces == ["step"] and len(list(cache.dir.glob("step-*.exported"))) == 1

    traces.clear()
    warm = make_unit(traces)  # what a fresh process builds: a new unit, nothing traced yet
    out = warm(STATE, 2.0)
    assert traces == [], "the stored program ran; the function was not traced"
    assert isinstance(out[0], Counter) and set(out[1]) == {"norm", "first"}
    assert same_bits(out, first) and same_bits(out, reference)
    assert isinstance(warm._compiled.result(), aot._FlatExecutable)
    assert warm._compiled.result().compiled.as_text().startswith("HloModule jit_step"), "named after its unit"


def test_background_compile_loads_the_program_without_asking_for_abstract_args(cache):
    make_unit([])(STATE, 2.0)
    traces, asked = [], []
    warm = make_unit(traces)
    warm.compile_in_background(lambda: asked.append(1) or (STATE, 2.0)).result(timeout=60)
    assert asked == [] and traces == []
    assert same_bits(warm(STATE, 2.0), make_unit([])(STATE, 2.0))


def test_another_key_or_a_damaged_file_is_traced_again(cache):
    make_unit([])(STATE, 2.0)
    traces = []
    make_unit(traces, key="other config")(STATE, 2.0)
    assert traces == ["step"], "a program is only found under its whole key"

    for path in cache.dir.glob("step-*.exported"):
        path.write_bytes(b"\0garbage" * 10)
    traces.clear()
    out = make_unit(traces)(STATE, 2.0)
    assert traces == ["step"] and same_bits(out, jax.jit(make_unit([]).jitted.__wrapped__)(STATE, 2.0))
    traces.clear()
    make_unit(traces)(STATE, 2.0)
    assert traces == [], "the damaged program was replaced"


def test_other_signatures_still_go_through_jit(cache):
    unit = make_unit([])
    unit(STATE, 2.0)
    longer = Counter(jnp.ones(7, jnp.float32), jnp.int32(3))
    out = unit(longer, 2.0)
    assert out[0].x.shape == (7,) and unit.jitted._cache_size() == 1


def test_an_output_with_the_run_state_structure_is_rebuilt_from_it(cache):
    structure = jax.tree_util.tree_structure(STATE)

    def fresh():
        return Counter(jnp.zeros(5, jnp.float32), jnp.int32(7))

    cold = BackgroundCompiled(jax.jit(fresh), "fresh", lambda: "k", lambda: structure)()
    warm_unit = BackgroundCompiled(jax.jit(fresh), "fresh", lambda: "k", lambda: structure)
    warm = warm_unit()
    assert isinstance(warm_unit._compiled.result(), aot._FlatExecutable)
    assert isinstance(warm, Counter) and same_bits(warm, cold)


def test_describe_refuses_a_structure_it_cannot_spell():
    tree = jax.tree_util.tree_structure(STATE)
    with pytest.raises(programs.NotExportable):
        programs.describe(tree, [], None)
    desc = programs.describe(jax.tree_util.tree_structure((STATE, {"a": 1, "b": [2, None]})), [tree], None)
    assert desc == {"tuple": [{"arg": 0}, {"dict": {"a": "leaf", "b": {"list": ["leaf", None]}}}]}


def test_evocontrol_units_load_from_disk_in_a_new_process_with_the_same_bits(cache, monkeypatch):
    """The run's four units, exported by one EvoControl and loaded by a second (as a new process would): the second
    traces neither the PPO update nor an episode, JAX's persistent cache serves every one of its compiles, and every
    output has the first one's bits."""
    from evoctl.config import load_config
    from evoctl.control.bilevel import BiLevel
    from evoctl.control.methods import build_bilevel
    from evoctl.learn import ppo
    from evoctl.learn.evocontrol import EvoControl
    from evoctl.runtime.units import Units

    traced = []
    for cls, name in ((ppo.PPO, "update"), (ppo.PPO, "episode_starts"), (BiLevel, "episode_return")):
        real = getattr(cls, name)
        monkeypatch.setattr(cls, name, lambda *a, _real=real, _name=name, **k: traced.append(_name) or _real(*a, **k))

    cfg = load_config("configs/tiny.yaml")

    def run_units(u):
        u.compile_in_background()
        state = u.init()
        state, ppo_metrics = u.ppo_update(state)
        es_state = u.start_es(state.replace(alpha=jnp.float32(0.5)))
        fitness = u.slice_fitness(u.es_inputs(es_state), 0, cfg.es.pop_size)
        told, tell_metrics = u.tell(es_state, jnp.asarray(fitness))
        u.wait_for_compiles()
        return state, ppo_metrics, fitness, told, tell_metrics

    with every_compile_kept():
        first = run_units(Units(EvoControl.from_config(cfg, build_bilevel(cfg))))
    assert {"update", "episode_starts", "episode_return"} <= set(traced)
    traced.clear()
    second_units = Units(EvoControl.from_config(cfg, build_bilevel(cfg)))
    with persistent_cache_lookups() as lookups:
        second = run_units(second_units)
    assert traced == [], "nothing of the units was traced in the warm process"
    # A loaded program is the very module the exporting process compiled: JAX's cache serves every compile.
    assert lookups["asked"] >= 5 and lookups["served"] == lookups["asked"], lookups
    u = second_units
    units = u.init.unit, u.ppo_episode_starts, u.ppo_step, u.evaluate_chunk, u.tell
    assert all(isinstance(u._compiled.result(), aot._FlatExecutable) for u in units)
    assert same_bits(first, second)
    assert np.unique(np.asarray(first[2])).size > 1, "members differ at alpha = 0.5: a real generation was compared"

    # Another training seed of the config: its seed is the initial state's input, so it finds seed 0's programs.
    other = EvoControl.from_config(cfg.seed_config(1), build_bilevel(cfg))
    third_units = Units(other)
    with persistent_cache_lookups() as lookups:
        third = run_units(third_units)
    assert traced == [] and lookups["served"] == lookups["asked"], lookups
    assert same_bits(third_units.init(), jax.jit(other.init)()), "seed 1's own initial state"
    assert not np.array_equal(np.asarray(third[2]), np.asarray(first[2])), "another seed, another generation"


def test_a_unit_called_inside_a_trace_is_traced_into_it(cache):
    traces = []
    unit = make_unit(traces)
    shapes = jax.eval_shape(lambda s: unit(s, 2.0), STATE)
    assert shapes[0].x.shape == (5,) and unit._compiled is None, "no program was made from tracers"
    assert same_bits(unit(STATE, 2.0), jax.jit(make_unit([]).jitted.__wrapped__)(STATE, 2.0))


# A unit of the run's kind (a pytree state in and out, random keys, a scan), run by a fresh process set up as the CLI
# sets itself up (evoctl's own cache directory and compile-time minimum).
_FRESH_PROCESS = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
from flax import struct
sys.path.insert(0, "tests")
from cache_lookups import persistent_cache_lookups
from evoctl.runtime.compile import BackgroundCompiled
from evoctl.runtime.environment import use_compilation_cache

jax.config.update("jax_platforms", "cpu")
use_compilation_cache()
traced = []

@struct.dataclass
class Walk:
    x: jax.Array
    key: jax.Array

def walk(state, scale):
    traced.append("walk")
    step = lambda x, k: (jnp.tanh(x + scale * jax.random.normal(k, x.shape)), jnp.sum(x))
    x, sums = jax.lax.scan(step, state.x, jax.random.split(state.key, 8))
    return state.replace(x=x, key=jax.random.fold_in(state.key, 1)), {"sums": sums}

with persistent_cache_lookups() as lookups:
    state = Walk(jnp.zeros(4, jnp.float32), jax.random.PRNGKey(0))
    out = BackgroundCompiled(jax.jit(walk), "walk", lambda: "key", None)(state, jnp.float32(0.5))
    bits = [np.asarray(a).tobytes().hex() for a in jax.tree_util.tree_leaves(out)]
print(json.dumps({**lookups, "traced": traced, "bits": bits}))
"""


def test_a_second_fresh_process_compiles_nothing(tmp_path):
    """Two fresh processes one after the other (other hash seeds), the second with the first's cache moved to
    another directory: it loads the stored program and JAX's persistent cache serves every compile it asks for, so
    it neither traces nor compiles, and it computes the first one's bits. (JAX's keys name the cache directory unless
    `use_compilation_cache` leaves XLA's GPU caches out, as it does on a CPU.)"""
    import json
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k not in (
        "JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "EVOCTL_COMPILATION_CACHE")}
    env.update(XDG_CACHE_HOME=str(tmp_path), JAX_PLATFORMS="cpu", PYTHONPATH=str(root))

    def fresh_process(hash_seed: str) -> dict:
        done = subprocess.run([sys.executable, "-c", _FRESH_PROCESS], cwd=root, capture_output=True, text=True,
                              timeout=120, env={**env, "PYTHONHASHSEED": hash_seed})
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    cold = fresh_process("1")
    shutil.move(tmp_path / "evoctl", tmp_path / "moved" / "evoctl")  # a cache restored elsewhere (CI, another mount point)
    env["XDG_CACHE_HOME"] = str(tmp_path / "moved")
    warm = fresh_process("2")
    assert cold["traced"] == ["walk"] and cold["asked"] >= 1 and cold["served"] == 0, "a fresh cache compiled"
    assert warm["traced"] == [], "the stored program ran"
    assert warm["asked"] == cold["asked"] and warm["served"] == warm["asked"], f"cache misses: {cold} then {warm}"
    assert warm["bits"] == cold["bits"]
    assert len(list((tmp_path / "moved" / "evoctl" / "jax" / "evoctl-programs").glob("walk-*.exported"))) == 1


def test_evaluation_programs_are_stored_and_every_seed_of_a_config_shares_them(cache, monkeypatch):
    """`evoctl eval` and `report` in a warm process: the episode program comes from the program cache (no tracing),
    seed 1's run finds the program seed 0's stored (the training seed is not traced into evaluation), and the
    returns are bitwise those of the plain jit path (the trace program takes the same path: `_program`)."""
    from pathlib import Path

    from evoctl.config import load_config
    from evoctl.eval import evaluate
    from evoctl.learn.evocontrol import EvoControl

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml", [])
    fresh = lambda seed: EvoControl.from_config(cfg.seed_config(seed))  # noqa: E731 - a new process's EvoControl
    # Compiled: run eagerly, init is hundreds of one-op compiles (docs/performance.md 4.7). Seed 0's evaluation is
    # given seed 1's initial state: the state is the program's input, and only the program is under test.
    state = jax.jit(fresh(1).init)()
    monkeypatch.setattr(ProgramCache, "default", classmethod(lambda cls: None))
    plain = evaluate.evaluate_returns(fresh(1), state, 4, 7)
    monkeypatch.setattr(ProgramCache, "default", classmethod(lambda cls: cache))
    evaluate.evaluate_returns(fresh(0), state, 4, 7)  # seed 0's run stores the program
    assert len(list(cache.dir.glob("eval_returns_trained-*.exported"))) == 1

    ec = fresh(1)
    warm = evaluate.evaluate_returns(ec, state, 4, 7)
    assert len(list(cache.dir.glob("eval_returns_trained-*.exported"))) == 1, "seed 1 found seed 0's program"
    assert isinstance(evaluate._PROGRAMS[ec]["returns", "trained", 4]._compiled.result(), aot._FlatExecutable)
    assert np.array_equal(warm, plain)
    assert np.abs(plain).max() > 0  # real episodes, not zeros


def test_a_program_with_a_host_callback_runs_through_plain_jit_and_is_not_stored(cache):
    seen = []

    def step(x):
        jax.debug.callback(lambda v: seen.append(float(v)), x[0])
        return x * 2

    unit = BackgroundCompiled(jax.jit(step), "with_callback", lambda: "k")
    out = unit(jnp.arange(3.0))
    assert np.array_equal(np.asarray(out), [0.0, 2.0, 4.0]) and seen == [0.0]
    assert not list(cache.dir.glob("with_callback-*"))
