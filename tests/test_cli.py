"""The command line: bad input is one line and exit status 2; train -> eval; kill-and-resume is exact."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoctl.cli import main
from evoctl.config import load_config
from evoctl.io.metrics import read_metrics
from evoctl.learn.evocontrol import EvoControl
from evoctl.runtime.units import Units, units_for
from evoctl.training import Run, run_to_end

TINY = "configs/tiny.yaml"


@pytest.mark.parametrize(
    "args, field",
    [
        (["--set", "env=ant_moon"], "env"),
        (["--set", "method=pd_magic"], "method"),
        (["--set", "variant=everything"], "variant"),
        (["--set", "es.popsize=4"], "es.popsize"),
        (["--set", "ppo.num_envs=many"], "ppo.num_envs"),
        (["--set", "control.G=0"], "control.G"),
        (["--set", "control.kp=-1"], "control.kp"),
        (["--set", "control.kd=[-0.1]"], "control.kd"),
        (["--set", "env=ant", "--set", "control.kp=[1, 2]"], "control.kp"),  # Ant has 8 actuated joints
        (["--set", "es.pop_size=7"], "es.pop_size"),
        (["--set", "nonsense"], "nonsense"),
    ],
)
def test_bad_config_values_exit_2_with_one_line(tmp_path, capsys, args, field):
    run_dir = tmp_path / "run"
    code = main(["train", TINY, "--run-dir", str(run_dir), *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and field in err, err
    assert not run_dir.exists(), "a rejected config must not leave a run directory behind"


def test_an_unknown_env_is_refused_with_the_known_names(tmp_path, capsys):
    from evoctl.config import ENVS

    assert main(["train", TINY, "--run-dir", str(tmp_path / "run"), "--set", "env=antt"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "env: unknown value 'antt'" in err
    assert all(f"'{name}'" in err for name in ENVS), err


def test_unreachable_cluster_exits_1_and_leaves_no_run_dir(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        nobody = f"127.0.0.1:{s.getsockname()[1]}"
    run_dir = tmp_path / "run"
    assert main(["train", TINY, "--run-dir", str(run_dir), "--address", nobody]) == 1  # not bad input: a service error
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"cannot reach Ray at {nobody}" in err, err
    assert not run_dir.exists(), "a cluster that cannot be reached must not leave a run directory behind"


def test_compilation_cache_default_respects_existing_and_off(tmp_path):
    import jax

    from evoctl.runtime.environment import use_compilation_cache

    configured = jax.config.jax_compilation_cache_dir
    assert configured and use_compilation_cache({}) == configured  # the test session's cache is kept

    class FreshConfig:  # a process where nothing configured a cache
        jax_compilation_cache_dir = None
        jax_persistent_cache_min_compile_time_secs = 1.0  # JAX's default
        jax_persistent_cache_enable_xla_caches = "xla_gpu_per_fusion_autotune_cache_dir"  # JAX's default
        jax_platforms = "cuda"  # a GPU may compute: XLA's GPU caches stay

        def __init__(self):
            self.updates = []

        def update(self, key, value):
            self.updates.append((key, value))

    fresh = FreshConfig()
    assert use_compilation_cache({"EVOCTL_COMPILATION_CACHE": "off"}, fresh) is None and fresh.updates == []
    path = use_compilation_cache({"XDG_CACHE_HOME": str(tmp_path)}, fresh)
    assert path == str(tmp_path / "evoctl" / "jax") and ("jax_compilation_cache_dir", path) in fresh.updates
    keep_all = ("jax_persistent_cache_min_compile_time_secs", 0.0)
    assert keep_all in fresh.updates  # small compiles are kept too
    moved = FreshConfig()
    moved.jax_compilation_cache_dir = str(tmp_path / "shared")  # JAX_COMPILATION_CACHE_DIR: the same minimum
    assert use_compilation_cache({}, moved) == moved.jax_compilation_cache_dir and moved.updates == [keep_all]
    # One spelling per directory (JAX's keys hold it); on a CPU, keys without the directory: a moved cache still hits.
    relative = FreshConfig()
    relative.jax_compilation_cache_dir, relative.jax_platforms = "cache/../jax", "cpu"
    here = os.path.realpath("jax")
    assert use_compilation_cache({}, relative) == here and ("jax_compilation_cache_dir", here) in relative.updates
    assert ("jax_persistent_cache_enable_xla_caches", "none") in relative.updates
    users = FreshConfig()
    users.jax_platforms = "cpu"
    use_compilation_cache({"JAX_PERSISTENT_CACHE_ENABLE_XLA_CACHES": "all", "XDG_CACHE_HOME": str(tmp_path)}, users)
    assert not any(key == "jax_persistent_cache_enable_xla_caches" for key, _ in users.updates + fresh.updates)
    chosen = FreshConfig()  # the user's own minimum is kept
    use_compilation_cache({"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1", "XDG_CACHE_HOME": str(tmp_path)}, chosen)
    assert keep_all not in chosen.updates


def test_missing_and_empty_config_files(tmp_path, capsys):
    assert main(["train", str(tmp_path / "nope.yaml")]) == 2
    assert "no such config file" in capsys.readouterr().err
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert main(["train", str(empty)]) == 2
    assert "empty" in capsys.readouterr().err


def test_real_process_exit_status_and_no_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "evoctl", "train", TINY, "--set", "env=nope"],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and out.stderr.strip().splitlines() == [out.stderr.strip()]
    assert out.stderr.startswith("evoctl: error: env:")


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "tiny"
    assert main(["train", TINY, "--run-dir", str(run_dir), "--in-process"]) == 0
    return run_dir


def test_eval_final_alpha_zero_is_beta_nn_alone_and_section_the_last_sections_blend(trained_run, capsys):
    """One trained state, two controllers: `section` (the default, bitwise) is the state's own blend (alpha = 1/K)
    and `zero` beta_NN alone, each as evaluating BetaParams(beta_flat, alpha) directly (a program compiled apart:
    to float32 rounding)."""
    from evoctl.control.bilevel import BetaParams
    from evoctl.eval.evaluate import evaluate_returns

    run, state, _ = Run.open(trained_run)
    ec = run.ec
    section = evaluate_returns(ec, state, 8, 5, final_alpha="section")
    zero = evaluate_returns(ec, state, 8, 5, final_alpha="zero")
    assert float(state.alpha) == 0.25 and np.array_equal(section, evaluate_returns(ec, state, 8, 5))
    policy, params = ec.ppo.policy(deterministic=True), ec.ppo.policy_params(state.ppo)
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    # alpha an argument, not a constant: one compile serves both controllers
    direct = jax.jit(jax.vmap(lambda k, beta: ec.bilevel.episode_return(k, policy, params, beta), in_axes=(0, None)))
    for alpha, got in ((state.alpha, section), (np.float32(0.0), zero)):
        beta = BetaParams(state.beta_flat, jnp.asarray(alpha, jnp.float32))
        np.testing.assert_allclose(got, np.asarray(direct(keys, beta)), rtol=1e-5)  # another compile: float32 rounding
    assert not np.allclose(section, zero)
    assert main(["eval", str(trained_run), "--episodes", "8", "--json", "--final-alpha", "zero"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["alpha"] == 0.0 and result["final_alpha"] == "zero"


def files_of(d) -> dict:
    return {p: p.stat().st_mtime_ns for p in sorted(d.rglob("*"))}


def test_train_again_finds_its_run_finished_and_refuses_another_config(trained_run, tmp_path, capsys):
    before = files_of(trained_run)
    assert main(["train", TINY, "--run-dir", str(trained_run), "--in-process"]) == 0  # a job's retry after the end
    assert "trained to the end already" in capsys.readouterr().out
    assert main(["train", TINY, "--run-dir", str(trained_run), "--in-process", "--set", "ppo.lr=0.001"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "another config (ppo.lr: 0.0003 there, 0.001 here)" in err, err
    assert main(["train", TINY, "--run-dir", str(trained_run), "--seeds", "0", "1", "--in-process"]) == 2
    assert "seeds: null there, [0, 1] here" in capsys.readouterr().err
    assert files_of(trained_run) == before, "a refused or finished run is left as it was"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("not a run")
    assert main(["train", TINY, "--run-dir", str(tmp_path / "other"), "--in-process"]) == 2
    assert "not empty and holds no evoctl run" in capsys.readouterr().err


def test_resume_refuses_to_set_keys_that_change_results(trained_run, capsys):
    before = files_of(trained_run)
    assert main(["resume", str(trained_run), "--set", "ppo.lr=0.001", "--set", "checkpoint.keep=5"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and err.startswith("evoctl: error: ppo.lr: cannot change when a run continues")
    assert main(["resume", str(trained_run), "--set", "checkpoint.kep=5"]) == 2
    assert "checkpoint.kep: unknown key (did you mean checkpoint.keep?)" in capsys.readouterr().err
    assert files_of(trained_run) == before


def test_training_returns_only_after_its_background_compiles(trained_run, tmp_path):
    """Resuming a finished run starts background compiles that it never uses. A process that exits while XLA compiles
    in a thread aborts (tried: "FATAL: exception not rethrown", exit 134), so `train` waits for every one of them."""
    import shutil

    shutil.copytree(trained_run, tmp_path / "done")
    run, state, _ = Run.open(tmp_path / "done")
    assert run.progress(state)["phase"] == "done"
    run.units = Units(EvoControl.from_config(run.cfg, run.ec.bilevel))  # its own: the shared ones compiled long ago
    run.train(state)
    started = run.units._background
    assert len(started) >= 3 and all(f.done() for f in started)


def test_eval_json(trained_run, capsys):
    assert main(["eval", str(trained_run), "--episodes", "8", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("env", "method", "variant", "episodes", "mean_return", "ci95", "returns"):
        assert key in result
    assert result["episodes"] == 8 and len(result["returns"]) == 8
    assert result["mean_return"] == pytest.approx(np.mean(result["returns"]))
    assert result["method"] == "evocontrol" and result["variant"] == "full_state"


def test_eval_rho_refused_where_there_is_no_evolved_low_level(tmp_path, capsys):
    from evoctl.rundir import create

    run_dir = create(tmp_path / "pd", load_config(TINY, ["method=pd_position"]))
    assert main(["eval", str(run_dir), "--rho", "random"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and "--rho random: only for evocontrol runs" in err and "pd_position" in err
    assert main(["eval", str(tmp_path / "nope"), "--rho", "zero"]) == 2
    assert "no such run directory" in capsys.readouterr().err and not (tmp_path / "nope").exists()
    assert main(["eval", str(run_dir), "--html", str(tmp_path / "missing" / "r.html")]) == 2
    assert "--html" in capsys.readouterr().err


def _leaves(state):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]


class Kill(Exception):
    pass


def train_until_killed(run, units: int) -> None:
    """Train, dying (as a SIGKILL would, between two units) after `units` units."""
    count = {"n": 0}

    def progress(info):
        count["n"] += 1
        if count["n"] == units:
            raise Kill

    with pytest.raises(Kill):
        run.train(progress=progress)


def assert_same_bits(a_state, b_state) -> None:
    for a, b in zip(_leaves(a_state), _leaves(b_state)):
        assert np.array_equal(a, b)


@pytest.fixture(scope="module")
def uninterrupted():
    cfg = load_config(TINY)
    return run_to_end(units_for(cfg)), cfg


@pytest.mark.parametrize("kill_after_units", [1, 3, 7, 12])
def test_kill_and_resume_equals_uninterrupted(tmp_path, uninterrupted, kill_after_units):
    """Killed after any unit (mid PPO phase, between generations, at a section end) and resumed: same bits."""
    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    train_until_killed(run, kill_after_units)
    resumed, state, warnings = Run.open(tmp_path / "run")
    assert state is not None and not warnings
    final = resumed.train(state)
    assert_same_bits(reference, final)


def test_kill_during_a_checkpoint_write(tmp_path, uninterrupted, monkeypatch):
    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    import evoctl.io.checkpoint as ck

    real_replace, calls = ck.os.replace, {"n": 0}

    def dying_replace(src, dst):
        calls["n"] += 1
        if calls["n"] == 5:  # the 5th checkpoint write dies between writing its temp file and the rename
            raise Kill
        return real_replace(src, dst)

    monkeypatch.setattr(ck.os, "replace", dying_replace)
    with pytest.raises(Kill):
        run.train()
    monkeypatch.setattr(ck.os, "replace", real_replace)
    resumed, state, _ = Run.open(tmp_path / "run")
    final = resumed.train(state)
    assert_same_bits(reference, final)


def test_the_loop_reads_the_device_in_batches(tmp_path, uninterrupted, monkeypatch):
    """Each separate read of a device scalar is a round trip (about 1 ms on a GPU, and the loop's progress alone
    was a dozen of them a unit): the training loop reads its counters, metrics and checkpoints through batched
    `jax.device_get`, never an array converted to a Python number in the loop's thread."""
    import threading

    from jax._src.array import ArrayImpl

    reads, loop_thread = [], threading.get_ident()
    for name in ("__int__", "__float__", "__bool__", "__index__"):
        def counting(self, *args, _real=getattr(ArrayImpl, name), _name=name):
            if threading.get_ident() == loop_thread:
                reads.append(_name)
            return _real(self, *args)

        monkeypatch.setattr(ArrayImpl, name, counting)
    # And how many batched reads each unit makes (the writer thread's checkpoint copies are not the loop's).
    batches, per_unit, real_get = [0], [], jax.device_get

    def counting_get(tree):
        if threading.get_ident() == loop_thread:
            batches[0] += 1
        return real_get(tree)

    monkeypatch.setattr(jax, "device_get", counting_get)

    def after_unit(info):
        per_unit.append((info["kind"], batches[0]))
        batches[0] = 0

    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    final = run.train(progress=after_unit)
    monkeypatch.undo()
    assert reads == [], f"{len(reads)} scalar reads in the loop: {sorted(set(reads))}"
    # One read a unit (its progress and metrics together): in-process, a generation's inputs and fitness stay on
    # the device.
    expected = {"ppo": 1, "phase": 1, "section": 1, "es": 1}
    assert {kind for kind, _ in per_unit} == set(expected)
    before_the_loop = 1  # the start state's progress
    assert [n for _, n in per_unit] == [before_the_loop + expected[per_unit[0][0]]] + [
        expected[kind] for kind, _ in per_unit[1:]
    ], per_unit
    assert_same_bits(reference, final)


def test_checkpoints_are_written_while_training_goes_on(tmp_path, uninterrupted, monkeypatch):
    """The loop hands a checkpoint to the writer thread and runs the next unit: the writer here waits for that
    unit's progress report (it would time out if the loop waited for the write). Every unit ran the executable
    compiled in the background (nothing went through jit), and the run's bits are those of `run_to_end`."""
    import threading

    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    run.units = Units(EvoControl.from_config(cfg, run.ec.bilevel))  # its own, so the check sees only this run's
    next_unit_ran, overlapped = threading.Event(), []
    real_write = run._write

    def slow_write(*args):
        overlapped.append(next_unit_ran.wait(timeout=60))
        next_unit_ran.clear()
        return real_write(*args)

    monkeypatch.setattr(run, "_write", slow_write)
    final = run.train(progress=lambda info: next_unit_ran.set())
    assert len(overlapped) > 3 and all(overlapped), "each write overlapped the unit after it"
    u = run.units
    units = u.init.unit, u.ppo_episode_starts, u.ppo_step, u.evaluate_chunk, u.tell
    assert [u.jitted._cache_size() for u in units] == [0] * 5, "nothing went through jit"
    started = {id(f) for f in run.units._background}
    assert all(id(u._compiled) in started for u in units), "the loop ran the background-compiled units"
    assert_same_bits(reference, final)
    _, state, _ = Run.open(tmp_path / "run")
    assert_same_bits(reference, state)


def test_train_again_on_a_half_finished_run_dir_continues_it_bitwise(tmp_path, uninterrupted, capsys):
    """A job run again (a RayJob's retry, a restarted pod) runs the same `evoctl train` command: it continues the run
    from its newest checkpoint, and ends with the uninterrupted run's bits; TensorBoard shows each step once."""
    from tb_events import tb_scalars

    from evoctl.io.checkpoint import read_metadata

    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    train_until_killed(run, 7)
    assert main(["train", TINY, "--run-dir", str(tmp_path / "run"), "--in-process"]) == 0
    out = capsys.readouterr().out
    assert "continuing " in out and f"jax {jax.__version__} on {jax.default_backend()}" in out
    resumed, state, _ = Run.open(tmp_path / "run")
    assert_same_bits(reference, state)
    runtime = read_metadata(resumed.checkpoints.list()[-1])["runtime"]
    assert runtime == {"backend": jax.default_backend(), "devices": [f"{d.platform}:{d.id} {d.device_kind}"
                                                                     for d in jax.devices()], "jax": jax.__version__}
    shown = tb_scalars(tmp_path / "run" / "tb")
    assert shown and all(len(v) == 1 for v in shown.values())
    logged = {(f"{r['kind']}/{r['name']}", r["step"]): r["value"] for r in read_metrics(tmp_path / "run")}
    assert {k: v[0] for k, v in shown.items()} == pytest.approx(logged)  # float32 in TensorBoard


def test_resume_with_other_settings_is_the_same_run(tmp_path, uninterrupted, capsys):
    """`resume --set` of keys that cannot change results (checkpoint cadence, workers): the same bits, and the run
    directory's config says which settings it continued with."""
    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    train_until_killed(run, 3)
    assert main(["resume", str(tmp_path / "run"), "--in-process", "--set", "checkpoint.keep=5",
                 "--set", "service.workers=2", "--set", "checkpoint.every=section"]) == 0
    assert "resuming " in capsys.readouterr().out
    resumed, state, _ = Run.open(tmp_path / "run")
    assert_same_bits(reference, state)
    assert resumed.cfg.checkpoint.keep == 5 and resumed.cfg.service.workers == 2
    assert load_config(tmp_path / "run" / "config.yaml") == resumed.cfg


def test_piped_train_prints_status_lines_while_it_runs(tmp_path):
    """stderr a pipe (nohup, `| tee`, `ray job logs`, kubectl logs): plain status lines come while the run trains."""
    import os

    proc = subprocess.Popen([sys.executable, "-m", "evoctl", "train", TINY, "--run-dir", str(tmp_path / "run"),
                             "--in-process"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "EVOCTL_STATUS_EVERY": "0.1"})
    try:
        first = proc.stderr.readline()
        running = proc.poll() is None  # the line came while the run went on
        rest = proc.stderr.read().splitlines()
        assert proc.wait(timeout=600) == 0
    finally:
        proc.kill()
    assert running and first.startswith("section 1/4 ") and " | env steps " in first and " | eta " in first, first
    assert "\x1b" not in first + "".join(rest), "no terminal control codes in a log"
    assert any(line.startswith("section 3/4 ppo 0/2") for line in rest)  # the end of section 2
    assert rest[-1].startswith("section 4/4 done") and "env steps 41.98k/41.98k (100%)" in rest[-1]
    assert "eta 0:00:00" in rest[-1]


def test_corrupt_newest_checkpoint_falls_back(tmp_path, uninterrupted, capsys):
    reference, cfg = uninterrupted
    run = Run.create(tmp_path / "run", cfg)
    train_until_killed(run, 6)
    files = run.checkpoints.list()
    newest = files[-1]
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # truncated mid-file
    assert main(["resume", str(tmp_path / "run"), "--in-process"]) == 0
    err = capsys.readouterr().err
    assert newest.name in err and "warning" in err
    assert newest.exists(), "a bad checkpoint is never deleted"
    _, state, _ = Run.open(tmp_path / "run")
    assert_same_bits(reference, state)
