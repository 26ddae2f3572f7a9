"""A whole (tiny) EvoControl run on a Brax suite env with termination (InvertedPendulum, the cheapest to compile):
killed and resumed it is the same bits as uninterrupted, and Ray workers give the in-process bits."""

from __future__ import annotations

from pathlib import Path

import pytest
import ray

from bits import assert_same_bits

from evoctl.config import load_config
from evoctl.io.metrics import read_metrics
from evoctl.runtime.units import units_for
from evoctl.service.driver import RayExecutor
from evoctl.service.learner import RemoteLearner
from evoctl.service.workers import ESWorkerPool
from evoctl.training import Run, run_to_end

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"
OVERRIDES = ["env=inverted_pendulum", "control.episode_steps=200"]
READY_S = 300

pytestmark = pytest.mark.timeout(900)


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def cfg():
    return load_config(TINY, OVERRIDES)


@pytest.fixture(scope="module")
def reference(cfg):
    return run_to_end(units_for(cfg))


def test_kill_and_resume_equals_uninterrupted(cfg, reference, tmp_path):
    run = Run.create(tmp_path / "run", cfg)
    count = {"n": 0}

    def progress(info):
        count["n"] += 1
        if count["n"] == 5:  # inside the second section's PPO phase: PPO and ES state both in flight
            raise Kill

    with pytest.raises(Kill):
        run.train(progress=progress)
    resumed, state, warnings = Run.open(tmp_path / "run")
    assert state is not None and not warnings
    assert_same_bits(reference, resumed.train(state))
    # The pendulum does fall in this run, so it exercises termination: PPO's episodes (1 a step) end before the cap.
    returns = [r["value"] for r in read_metrics(run.dir, "ppo", "returned_episode_return")]
    assert returns and 0 < min(returns) < 200


def test_ray_workers_give_the_in_process_bits(cfg, reference, tmp_path):
    ray.init(address="local", num_cpus=3, include_dashboard=False, log_to_driver=False)  # never a cluster beside it
    try:
        pool = ESWorkerPool(cfg, workers=2)
        learner = RemoteLearner(cfg, gpu=False)
        try:
            assert pool.wait_ready(2, READY_S) == 2
            final = Run.create(tmp_path / "ray", cfg).train(executor=RayExecutor(pool, learner))
        finally:
            pool.close()
            learner.close()
        assert_same_bits(reference, final)
    finally:
        ray.shutdown()
