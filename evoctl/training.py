"""One training run in a run directory (evoctl.rundir): the EvoControl state machine, its checkpoints, metrics
and progress.

How a generation's population is evaluated is pluggable: in-process (`EvoControl.evaluate_slice` over the whole
population) or by the Ray worker pool (evoctl.service). Everything else is the same code.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from evoctl import rundir
from evoctl.config import Config
from evoctl.io.checkpoint import CheckpointManager
from evoctl.io.metrics import MetricsLogger
from evoctl.learn.evocontrol import DONE, ES_PHASE, PHASE_NAMES, EvoControl, EvoState
from evoctl.rundir import RunDirError, check_new  # noqa: F401 - part of this module's interface

_PHASE_OF_NAME = {name: phase for phase, name in PHASE_NAMES.items()}


def _scalars(metrics: dict) -> dict:
    out = {}
    for k, v in metrics.items():
        a = np.asarray(v)
        if a.size == 1 and np.isfinite(a).all():  # -inf marks "none yet"; not a value to plot
            out[k] = float(a.reshape(()))
    return out


def state_template(ec: EvoControl):
    """The state's structure, shapes and dtypes, without running anything (to load checkpoints into)."""
    return ec.state_shapes()


class Run:
    def __init__(self, run_dir: str | Path, cfg: Config):
        self.dir = Path(run_dir)
        self.cfg = cfg
        self.ec = EvoControl.from_config(cfg)
        self.checkpoints = CheckpointManager(self.dir, keep=cfg.checkpoint.keep)
        self.wall_before = 0.0  # wall time of earlier sessions of this run (resume)
        self._writer: ThreadPoolExecutor | None = None  # writes the training loop's checkpoints, one at a time
        self._pending: Future | None = None

    # --- starting and resuming ----------------------------------------------------------------------------------
    check_new = staticmethod(check_new)

    @classmethod
    def create(cls, run_dir: str | Path, cfg: Config) -> "Run":
        return cls(rundir.create(run_dir, cfg), cfg)

    @classmethod
    def open(cls, run_dir: str | Path) -> tuple["Run", EvoState | None, list[str]]:
        """Open an existing run at its newest valid checkpoint. Returns (run, state or None, warnings)."""
        opened = rundir.open_run(run_dir)
        run = cls(opened.dir, opened.cfg)
        run.wall_before = opened.wall_before
        return run, opened.state, opened.warnings

    # --- checkpoints ----------------------------------------------------------------------------------------------
    def save(self, state: EvoState, wall_time: float) -> Path:
        """Write a checkpoint of `state` now; returns its path."""
        self.wait_for_saves()
        return self._write(state, wall_time)

    def save_in_background(self, state: EvoState, wall_time: float) -> None:
        """Checkpoint `state` while training goes on: copied to the host, serialised and written in the writer
        thread (the copy is one transfer per array, about 170 of them: 22 ms on an H100 at the paper's sizes; the
        state's arrays are immutable and no unit donates them, so the next unit can run meanwhile). Writes stay in
        order, at most one in flight; a failed write raises at the next save or at `wait_for_saves`. A run killed
        mid-write loses only that checkpoint (files appear atomically) and resumes, exactly, from the one before."""
        self.wait_for_saves()
        if self._writer is None:
            self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="evoctl-checkpoint")
        self._pending = self._writer.submit(self._write, state, wall_time)

    def wait_for_saves(self) -> Path | None:
        """Block until the background checkpoint (if any) is on disk; returns its path."""
        pending, self._pending = self._pending, None
        return pending.result() if pending is not None else None

    def _write(self, state: EvoState, wall_time: float) -> Path:
        host = jax.device_get(state)  # one batch of transfers; everything below reads the host copy
        progress = self.ec.progress(host)
        progress["wall_time"] = wall_time
        meta = {"format": rundir.FORMAT, "config": self.cfg.model_dump(mode="json"), "progress": progress}
        score = float(host.section_best_fitness) if progress["phase"] == PHASE_NAMES[ES_PHASE] else None
        return self.checkpoints.save(progress["units_done"], {"state": host}, meta, score=score)

    def _should_checkpoint(self, info: dict, kind: str) -> bool:
        """`info`: the state's `EvoControl.progress`, read once per unit."""
        if info["phase"] == PHASE_NAMES[DONE] or kind in ("section", "phase"):
            return True
        if kind == "es":
            return self.cfg.checkpoint.every == "generation"
        if kind == "ppo":
            return info["step"] % self.cfg.checkpoint.ppo_every == 0
        return False

    # --- the loop -----------------------------------------------------------------------------------------------
    def train(
        self,
        state: EvoState | None = None,
        evaluate: Callable | None = None,
        progress: Callable[[dict], None] | None = None,
        extra_metrics: Callable[[], dict] | None = None,
        ppo_update: Callable | None = None,
    ) -> EvoState:
        """Run (or continue) to the end, checkpointing and logging as configured. `evaluate` and `ppo_update`
        are passed to `EvoControl.advance` (None: in-process)."""
        # In-process units compile in the background: the ES ones while the PPO phase runs.
        self.ec.compile_in_background(init=state is None, ppo=ppo_update is None, evaluate=evaluate is None)
        try:
            return self._train(state, evaluate, progress, extra_metrics, ppo_update)
        finally:
            self.ec.wait_for_compiles()

    def _train(self, state, evaluate, progress, extra_metrics, ppo_update) -> EvoState:
        ec = self.ec
        start = time.monotonic()
        wall = lambda: self.wall_before + time.monotonic() - start
        if state is None:
            state = ec.init()
            self.save_in_background(state, 0.0)
        info = ec.progress(state)
        done = info["units_done"]
        metrics = MetricsLogger(self.dir, truncate_after={"ppo": done, "es": done, "section": done})
        try:
            while info["phase"] != PHASE_NAMES[DONE]:
                counters = (info["section"], _PHASE_OF_NAME[info["phase"]], info["step"])
                state, kind, unit_metrics = ec.advance(state, evaluate, ppo_update, counters)
                info, host_metrics = ec.progress_with(state, unit_metrics)  # one transfer a unit: ~1 ms on a GPU
                scalars = _scalars(host_metrics)
                if kind in ("ppo", "es", "section"):
                    values = dict(scalars)
                    if values.get("episodes", 1.0) == 0.0:  # no episode ended in this rollout: no return to report
                        values.pop("returned_episode_return", None)
                    values.update(alpha=info["alpha"], env_steps=info["env_steps"], wall_time=wall(), section=info["section"])
                    if kind == "es" and extra_metrics is not None:
                        values.update(extra_metrics())
                    metrics.log(kind, info["units_done"], values)
                if self._should_checkpoint(info, kind):
                    self.save_in_background(state, wall())
                    metrics.flush()
                if progress is not None:
                    progress({**info, "kind": kind, "metrics": scalars, "wall_time": wall()})
        finally:
            try:
                self.wait_for_saves()
            finally:
                metrics.close()
        return state
