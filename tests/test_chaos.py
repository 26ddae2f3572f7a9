"""The Ray service under chaos and load, long versions (`-m slow`; their CI-sized versions are in test_service.py,
on its cluster). Sized by EVOCTL_CHAOS_NODES x EVOCTL_CHAOS_CPUS (default 2 x 4: fake CPUs, eight workers on two
real cores; on a 16-core host, 4 x 4); the chaos test's kills at most every EVOCTL_CHAOS_GAP_S seconds (1).

- Chaos: `evoctl train` drives a run on a local cluster while a thread SIGKILLs a random ES worker mid-slice (at
  most one a second; an idle one if none is caught in a slice for a second) and, once, the PPO learner; once, the
  driver itself is SIGKILLed and the same `evoctl train` is run again. It ends bitwise the quiet (in-process) run,
  within the timeout.
- Load: every CPU an ES worker, and workers joining and leaving during the run: scaled up and down, SIGKILLed
  while compiling and mid-slice, a node added under `service.workers: auto`, a node removed (its workers not
  replaced). It ends bitwise the quiet run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from bits import assert_same_bits
from chaos import Churning, WorkerKiller, local_cluster, wait_dead

from evoctl.config import load_config
from evoctl.io.metrics import read_metrics
from evoctl.runtime.units import units_for
from evoctl.service.learner import RemoteLearner
from evoctl.service.workers import ESWorkerPool
from evoctl.training import Run, run_to_end

ROOT = Path(__file__).resolve().parents[1]
TINY = "configs/tiny.yaml"
NODES = int(os.environ.get("EVOCTL_CHAOS_NODES", "2"))
CPUS = int(os.environ.get("EVOCTL_CHAOS_CPUS", "4"))
WORKERS = NODES * CPUS
GAP_S = float(os.environ.get("EVOCTL_CHAOS_GAP_S", "1.0"))  # the chaos test's least time between two kills
READY_S = 600  # many workers starting at once on two busy cores

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


@pytest.fixture(scope="module")
def cluster():
    with local_cluster(NODES, CPUS) as c:
        yield c


def newest(run_dir: Path):
    _, state, warnings = Run.open(run_dir)
    assert state is not None and not warnings
    return state


def train_command(run_dir: Path, address: str, overrides: list[str], workers: int) -> list[str]:
    sets = [x for o in overrides for x in ("--set", o)]
    return [sys.executable, "-m", "evoctl", "train", TINY, *sets, "--run-dir", str(run_dir), "--address", address,
            "--workers", str(workers), "--status-every", "0.1"]


def test_chaos_killed_workers_and_a_killed_driver_end_bitwise_the_quiet_run(cluster, tmp_path):
    """3 workers, 12 members in 3 chunks: every generation split three ways. A worker killed mid-slice at most
    every GAP_S (an idle one where none is caught in a slice for GAP_S); the PPO learner once, mid-update if caught
    in one within 5 s (Ray restarts it and retries the update); the driver SIGKILLed in section 3 or 4 once two
    workers are down, and `evoctl train` run again on its run directory."""
    c, _ = cluster
    overrides = ["es.pop_size=12"]
    quiet = run_to_end(units_for(load_config(TINY, overrides)))
    run_dir = tmp_path / "run"
    command = train_command(run_dir, c.address, overrides, workers=3)
    with WorkerKiller(gap_s=GAP_S, idle_after_s=GAP_S) as killer:
        first = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            with WorkerKiller(method="PPOLearner.update", max_kills=1, keep=0, idle_after_s=5.0) as learner_killer:
                seen = []
                for line in first.stderr:  # a status line a unit: killed in section 3, after two workers
                    seen.append(line)
                    if line.startswith(("section 3/", "section 4/")) and len(killer.victims) >= 2:
                        first.send_signal(signal.SIGKILL)
                        break
            first.wait(timeout=60)
        finally:
            first.kill()
        assert first.returncode == -signal.SIGKILL, f"the run ended first ({len(killer.victims)} killed): {seen[-3:]}"
        assert len(learner_killer.victims) == 1, "the learner was not caught in an update"
        killed_at = Run.open(run_dir)[0].progress(newest(run_dir))
        assert killed_at["section"] >= 1, killed_at
        before_rerun = len(killer.victims)
        again = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert again.returncode == 0, again.stderr[-3000:]
    assert_same_bits(quiet, newest(run_dir))
    assert before_rerun >= 2 and wait_dead(killer.victims)  # and the second driver's, if it had two live at once


def test_load_many_workers_joining_and_leaving_end_bitwise_the_quiet_run(cluster, tmp_path):
    """Every CPU a worker (4 members a worker, in chunks of 4: every worker gets a slice), then per generation:
    half scaled away; all scaled back, two of the newcomers SIGKILLed while they compile (replaced); three
    SIGKILLed mid-slice (replaced); a node added under `service.workers: auto` (its workers join once compiled); a
    node removed (its workers lost with it and, the target following the cluster, not replaced)."""
    c, nodes = cluster
    cfg = load_config(TINY, [f"es.pop_size={4 * WORKERS}"])
    quiet = run_to_end(units_for(cfg))
    pool = ESWorkerPool(cfg, workers=WORKERS)
    learner = RemoteLearner(cfg, gpu=False)
    assert pool.wait_ready(timeout_s=READY_S) == WORKERS
    lost, killers, joined = pool.lost, [], []

    def churn(generation: int) -> None:
        if generation == 2:
            pool.scale(WORKERS // 2)  # the newest leave
        elif generation == 3:  # two of the newcomers are SIGKILLed while they compile: replaced
            with WorkerKiller(gap_s=0.0, max_kills=2, method="ESWorker.__init__") as compiling:
                pool.scale(WORKERS)
                assert pool.wait_ready(timeout_s=READY_S) == WORKERS
            killers.append(compiling)
        elif generation == 4:  # the killer catches them in this generation's slices
            killers.append(WorkerKiller(gap_s=0.0, max_kills=3))
            killers[-1].start()
        elif generation == 5:
            killers[-1].stop()
            pool.scale("auto")
            joined.append(c.add_node(num_cpus=2))
            c.wait_for_nodes()
        elif generation == 6:
            c.remove_node(nodes[-1])

    try:
        run = Run.create(tmp_path / "load", cfg)
        state = run.train(executor=Churning(pool, learner, churn))
    finally:
        pool.close()
        learner.close()
        victims = [pid for killer in killers for pid in killer.finish()]
    assert_same_bits(quiet, state)
    used = [r["value"] for r in read_metrics(run.dir, "es", "workers")]
    assert used[:3] == [WORKERS, WORKERS // 2, WORKERS], used
    assert len(victims) == 2 + 3 and wait_dead(victims)
    assert sum(r["value"] for r in read_metrics(run.dir, "es", "workers_lost")) >= 3 + 1, "the kills and the node"
    assert pool.lost - lost >= 2 + 3 + 1
