"""Several training seeds in one run: each seed is the run it would be alone (to float32 rounding on a CPU), a group
killed and resumed is the same bits as uninterrupted, Ray's worker count changes nothing, bad input is one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import ray

from evoctl.cli import main
from bits import assert_same_bits, leaves

from evoctl.config import load_config
from evoctl.io.metrics import read_curve, read_metrics
from evoctl.learn.seeds import seed_state
from evoctl.runtime.units import units_for
from evoctl.service.driver import RayExecutor
from evoctl.service.learner import RemoteLearner
from evoctl.service.workers import ESWorkerPool
from evoctl.training import Run, RunGroup, run_to_end

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"
SEEDS = [0, 1, 2]
READY_S = 300

pytestmark = pytest.mark.timeout(900)


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def cfg():
    # With the learning curve on (eval.every: it cannot change the bits, so every comparison below holds with it).
    return load_config(TINY, [f"seeds={SEEDS}", "eval.every=3", "eval.curve_episodes=2"])


@pytest.fixture(scope="module")
def uninterrupted(cfg, tmp_path_factory):
    run = RunGroup.create(tmp_path_factory.mktemp("group") / "run", cfg)
    return run, run.train()


def test_each_seed_of_a_group_is_that_seed_trained_alone(cfg, uninterrupted):
    """The batched program is not the single-seed one, so a CPU's float32 rounding may differ (measured on the tiny
    config: PPO's parameters and env states to a few 1e-8 of their scale, the ES state bitwise). Every float leaf
    agrees to 1e-5 of its scale, every integer, key and counter exactly. One seed is trained alone (each costs a
    whole run): the last, neither the group's first member nor the config's default seed, so neither a shifted
    index nor a key drawn from the default seed could pass."""
    _, group = uninterrupted
    i = len(SEEDS) - 1
    alone = run_to_end(units_for(cfg.seed_config(SEEDS[i])))
    for x, y in zip(leaves(seed_state(group, i)), leaves(alone)):
        assert x.dtype == y.dtype and x.shape == y.shape
        if x.dtype.kind == "f" and x.size:
            finite = np.isfinite(y)
            assert np.array_equal(np.isfinite(x), finite)
            scale = max(1.0, float(np.abs(y[finite]).max(initial=0.0)))
            assert float(np.abs(x[finite] - y[finite]).max(initial=0.0)) <= 1e-5 * scale
        else:
            assert np.array_equal(x, y)
    assert int(group.phase[0]) == 2 and not np.array_equal(np.asarray(group.beta_flat[0]), np.asarray(group.beta_flat[2]))


def test_each_seed_has_an_ordinary_run_directory(cfg, uninterrupted):
    run, group = uninterrupted
    curves = []
    for i, seed in enumerate(SEEDS):
        alone, state, warnings = Run.open(run.dir / f"s{seed}")
        assert not warnings and alone.cfg.seed == seed and alone.cfg.seeds is None
        assert_same_bits(state, seed_state(group, i))
        assert read_metrics(alone.dir, "es", "fitness_mean")
        curves.append(read_curve(alone.dir))  # each seed's learning curve, at tests/test_curve.py's points
        assert curves[-1]["step"].tolist() == [0, 5, 8, 10, 12, 14, 16]
    assert len({tuple(c["return_mean"].tolist()) for c in curves}) == len(SEEDS)  # its own policy's returns
    assert main(["eval", str(run.dir / "s2"), "--episodes", "4"]) == 0


@pytest.mark.parametrize("kill_after_units", [3, 9])
def test_a_group_killed_and_resumed_is_the_uninterrupted_group(cfg, uninterrupted, tmp_path, kill_after_units):
    """Killed mid-run, and once more with one seed's newest checkpoint missing (a kill while the seeds' checkpoints
    were being written): resumed from the newest unit every seed has, the same bits."""
    _, reference = uninterrupted
    run = RunGroup.create(tmp_path / "run", cfg)
    count = {"n": 0}

    def progress(info):
        count["n"] += 1
        if count["n"] == kill_after_units:
            raise Kill

    with pytest.raises(Kill):
        run.train(progress=progress)
    newest = run.seed_checkpoints[1].list()[-1]
    newest.unlink()  # seed 1 is one checkpoint behind the others
    resumed, state, warnings = RunGroup.open(run.dir)
    assert state is not None and not warnings
    assert resumed.progress(state)["units_done"] < run.seed_checkpoints[0].counter_of(run.seed_checkpoints[0].list()[-1])
    assert_same_bits(reference, resumed.train(state))
    for seed in SEEDS:  # each seed's learning curve: every point once
        assert sorted(r["step"] for r in read_metrics(run.dir / f"s{seed}", "eval", "return_mean")) == [
            0, 5, 8, 10, 12, 14, 16]


def test_train_again_continues_a_group_bitwise(cfg, uninterrupted, tmp_path, capsys):
    """`evoctl train --seeds ...` run again on its half-finished group continues it (here with other checkpoint
    settings, which every seed's config then says), to the uninterrupted group's bits; another group is refused."""
    _, reference = uninterrupted
    run = RunGroup.create(tmp_path / "run", cfg)
    count = {"n": 0}

    def progress(info):
        count["n"] += 1
        if count["n"] == 5:
            raise Kill

    with pytest.raises(Kill):
        run.train(progress=progress)
    train = ["train", str(TINY), "--run-dir", str(tmp_path / "run"), "--in-process"]
    assert main([*train, "--seeds", "0", "1"]) == 2
    assert "seeds: [0, 1, 2] there, [0, 1] here" in capsys.readouterr().err
    assert main([*train, "--seeds", *map(str, SEEDS), "--set", "checkpoint.keep=4"]) == 0
    assert "continuing " in capsys.readouterr().out
    resumed, state, warnings = RunGroup.open(tmp_path / "run")
    assert not warnings and resumed.cfg.checkpoint.keep == 4
    assert_same_bits(reference, state)
    for seed in SEEDS:
        # The result-free settings (checkpoint.*, the learning curve's eval keys) are the new command's.
        assert load_config(tmp_path / "run" / f"s{seed}" / "config.yaml") == cfg.seed_config(seed).model_copy(
            update={"checkpoint": resumed.cfg.checkpoint, "eval": resumed.cfg.eval})
def test_a_group_stopped_by_sigterm_resumes_to_the_uninterrupted_group(uninterrupted, tmp_path, monkeypatch,
                                                                       capsys):
    """SIGTERM during unit 9 (a PPO update no checkpoint follows): every seed's checkpoint of unit 9 written, exit
    143; while a seed's directory is locked the group is not resumed; then it resumes to the uninterrupted bits."""
    import os
    import signal

    from evoctl.rundir import LOCK_FILE, RunLock

    _, reference = uninterrupted
    run_dir = tmp_path / "run"
    real_record = RunGroup._record

    def record(self, logger, kind, info, *args):
        if info["units_done"] == 9 and kind == "ppo":
            os.kill(os.getpid(), signal.SIGTERM)
        return real_record(self, logger, kind, info, *args)

    monkeypatch.setattr(RunGroup, "_record", record)
    seeds = [str(s) for s in SEEDS]
    assert main(["train", str(TINY), "--seeds", *seeds, "--run-dir", str(run_dir), "--in-process"]) == 143
    assert capsys.readouterr().err.strip().endswith(f"after unit 9/16, checkpointed; continue with: evoctl resume "
                                                    f"{run_dir}")
    monkeypatch.undo()
    dirs = [run_dir] + [run_dir / f"s{s}" for s in SEEDS]
    assert not any((d / LOCK_FILE).exists() for d in dirs)
    assert all(Run.open(d)[0].checkpoints.list()[-1].name == "ckpt-00000009.parquet" for d in dirs[1:])
    with RunLock.acquire(run_dir / "s1", "evoctl resume"):  # e.g. `evoctl resume RUN_DIR/s1` running
        assert main(["resume", str(run_dir), "--in-process"]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and f"{run_dir / 's1'}: in use by evoctl resume (pid {os.getpid()}" in err, err
    assert not any((d / LOCK_FILE).exists() for d in dirs), "a refused resume leaves no lock behind"
    assert main(["resume", str(run_dir), "--in-process"]) == 0
    _, state, _ = RunGroup.open(run_dir)
    assert_same_bits(reference, state)


def test_a_diverging_seed_stops_the_group_naming_it(cfg, uninterrupted, tmp_path):
    import jax
    import jax.numpy as jnp

    from evoctl.training import Diverged, InProcessExecutor

    class PoisonSeed1(InProcessExecutor):
        def ppo_update(self, state):  # seed 1's rho gets a NaN before the group's 3rd update
            self.n = getattr(self, "n", 0) + 1
            if self.n == 3:
                params = jax.tree_util.tree_map(lambda x: x, state.ppo.params)  # a copy: the writer reads the state
                kernel = params["params"]["Dense_0"]["kernel"]
                params["params"]["Dense_0"]["kernel"] = kernel.at[1, 0, 0].set(jnp.nan)
                state = state.replace(ppo=state.ppo.replace(params=params))
            return super().ppo_update(state)

    run = RunGroup.create(tmp_path / "run", cfg)
    where = r"parameters of seed 1 of the group in the update at section 2/4 ppo step 0 \(unit 5/16\)"
    with pytest.raises(Diverged, match=where):
        run.train(executor=PoisonSeed1(run.units))
    assert [m.list()[-1].name for m in run.seed_checkpoints] == ["ckpt-00000004.parquet"] * len(SEEDS)


def test_ray_workers_give_a_groups_in_process_bits(cfg, uninterrupted, tmp_path):
    _, reference = uninterrupted  # the in-process group: its programs, compiled once, are the workers' cache hits
    ray.init(address="local", num_cpus=3, include_dashboard=False, log_to_driver=False)
    try:
        # Two workers, each scoring a share of every generation's population for all seeds at once (how the
        # count itself changes nothing is tests/test_service.py's one-and-three workers test).
        pool = ESWorkerPool(cfg, workers=2)
        learner = RemoteLearner(cfg, gpu=False)
        try:
            assert pool.wait_ready(2, READY_S) == 2
            final = RunGroup.create(tmp_path / "w2", cfg).train(executor=RayExecutor(pool, learner))
            assert_same_bits(reference, final)
        finally:
            pool.close()
            learner.close()
    finally:
        ray.shutdown()


@pytest.mark.parametrize("args, field", [
    (["--seeds", "1", "1"], "seeds"),
    (["--seeds", "1", "--seed", "2"], "--seeds"),
    (["--set", "seeds=[]"], "seeds"),
])
def test_bad_seeds_are_one_line_and_exit_2(args, field, tmp_path, capsys):
    assert main(["train", str(TINY), "--run-dir", str(tmp_path / "run"), "--in-process", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"evoctl: error: {field}") and not (tmp_path / "run").exists()
