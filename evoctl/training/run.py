"""One training run in a run directory (evoctl.rundir): the state machine stepped to the end (evoctl.training.machine),
with its checkpoints, metrics and progress.

Where the heavy units run is the executor's business (evoctl.training.executor: in-process, or the Ray service);
everything here is the same code either way.

How a run stops early, with its newest checkpoint intact either way:
- asked to (`should_stop`, e.g. SIGTERM through evoctl.training.stop.StopSignals): at the next unit boundary the
  last completed unit is checkpointed and `Interrupted` raised;
- a checkpoint that cannot be written (a full disk, a read-only volume): `WriteError` (evoctl.io.checkpoint), raised
  at the next save or at the end; the file it would have replaced, and every earlier one, is untouched;
- a diverging PPO update (a non-finite loss, gradient or parameter, flagged inside the update and read with its
  metrics): `Diverged`; that unit's state is never checkpointed, so the newest checkpoint is the last finite one.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from evoctl import rundir
from evoctl.config import Config
from evoctl.io.checkpoint import CheckpointManager
from evoctl.io.metrics import CURVE_KIND, MetricsLogger
from evoctl.learn.evocontrol import EvoState
from evoctl.learn.schedule import DONE, ES_PHASE, PHASE_NAMES, PHASE_OF_NAME, PPO_PHASE, read_progress
from evoctl.runtime.environment import runtime_info
from evoctl.runtime.units import units_for
from evoctl.training.curve import LearningCurve
from evoctl.training.executor import EVALUATE_UNIT, LOW_PPO_UNIT, PPO_UNIT, Executor, InProcessExecutor
from evoctl.training.machine import LOGGED_KINDS, advance
from evoctl.training.stop import Interrupted

log = logging.getLogger(__name__)

PPO_KINDS = ("ppo", "low_ppo")  # the units that are PPO updates (checked for divergence, checkpointed by ppo_every)


class Diverged(Exception):
    """A PPO update gave a non-finite loss, gradient or parameter (one line naming the unit)."""


def scalars(metrics: dict) -> dict:
    """A unit's metrics as plain floats, for logs and plots (-inf marks "none yet", not a value to plot)."""
    out = {}
    for k, v in metrics.items():
        a = np.asarray(v)
        if a.size == 1 and np.isfinite(a).all():
            out[k] = float(a.reshape(()))
    return out


def logged_values(values: dict, info: dict, extra: dict, wall_time: float) -> dict:
    """A unit's row in the metrics: its own values, where the run stands, and the executor's numbers."""
    logged = dict(values)
    if logged.get("episodes", 1.0) == 0.0:  # no episode ended in this rollout: no return to report
        logged.pop("returned_episode_return", None)
    logged.update(alpha=info["alpha"], env_steps=info["env_steps"], wall_time=wall_time, section=info["section"])
    logged.update(extra)
    return logged


def metrics_logger(run_dir: Path, units_done: int) -> MetricsLogger:
    """A run directory's metrics, rows after `units_done` dropped (a resumed run logs them again)."""
    return MetricsLogger(run_dir, truncate_after={kind: units_done for kind in (*LOGGED_KINDS, CURVE_KIND)})


class Run:
    def __init__(self, run_dir: str | Path, cfg: Config):
        self.dir = Path(run_dir)
        self.cfg = cfg
        self.units = units_for(cfg)
        self.ec = self.units.ec
        self.checkpoints = self._checkpoint_manager()
        self.wall_before = 0.0  # wall time of earlier sessions of this run (resume)
        self._writer: ThreadPoolExecutor | None = None  # writes the training loop's checkpoints, one at a time
        self._pending: Future | None = None
        self.last_checkpoint: Path | None = None  # the newest checkpoint this object wrote
        self.rejected: tuple = ()  # on `open`: the CheckpointErrors of the checkpoints passed over, newest first

    def _checkpoint_manager(self) -> CheckpointManager:
        return CheckpointManager(self.dir, keep=self.cfg.checkpoint.keep)

    # --- starting and resuming ----------------------------------------------------------------------------------
    @classmethod
    def create(cls, run_dir: str | Path, cfg: Config) -> "Run":
        return cls(rundir.create(run_dir, cfg), cfg)

    @classmethod
    def open(cls, run_dir: str | Path, settings: Config | None = None) -> tuple["Run", EvoState | None, list[str]]:
        """Open an existing run at its newest valid checkpoint. Returns (run, state or None, warnings).
        `settings`: the config to continue with, the run's own but in keys that cannot change results
        (`rundir.continue_with`)."""
        opened = rundir.open_run(run_dir)
        run = cls(opened.dir, rundir.continue_with(opened.dir, opened.cfg, settings))
        run.wall_before = opened.wall_before
        run.rejected = opened.rejected
        return run, opened.state, opened.warnings

    def progress(self, state: EvoState | None) -> dict:
        """Where `state` stands in the schedule; None: a run not started (its first PPO update next)."""
        schedule = self.ec.schedule
        if state is None:
            return schedule.progress(0, PPO_PHASE, 0, schedule.alphas[0])
        return read_progress(schedule, state)[0]

    # --- checkpoints ----------------------------------------------------------------------------------------------
    def save(self, state: EvoState, wall_time: float) -> Path:
        """Write a checkpoint of `state` now; returns its path."""
        self.wait_for_saves()
        return self._write(state, wall_time)

    def save_in_background(self, state: EvoState, wall_time: float) -> None:
        """Checkpoint `state` while training goes on: copied to the host, serialised and written in the writer
        thread (the state's arrays are immutable and no unit donates them, so the next unit can run meanwhile).
        Writes stay in order, at most one in flight; a failed write raises at the next save or at
        `wait_for_saves`. A run killed mid-write loses only that checkpoint (files appear atomically) and resumes,
        exactly, from the one before."""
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
        progress = self.progress(host)
        progress["wall_time"] = wall_time
        in_es = progress["phase"] == PHASE_NAMES[ES_PHASE] and not self.ec.schedule.low_ppo  # fitness to score
        for cfg, manager, one in self._checkpoint_targets(host):
            meta = rundir.checkpoint_metadata(cfg, progress, runtime_info())
            score = float(one.section_best_fitness) if in_es else None
            self.last_checkpoint = manager.save(progress["units_done"], {"state": one}, meta, score=score)
        return self.last_checkpoint

    def _checkpoint_targets(self, host: EvoState) -> list[tuple[Config, CheckpointManager, EvoState]]:
        """Where a checkpoint of `host` goes: (config, manager, state) for each run directory it is written to."""
        return [(self.cfg, self.checkpoints, host)]

    def _should_checkpoint(self, info: dict, kind: str) -> bool:
        """`info`: the state's progress, read once per unit."""
        if info["phase"] == PHASE_NAMES[DONE] or kind in ("section", "phase"):
            return True
        if kind in ("es", "rho_es"):
            return self.cfg.checkpoint.every == "generation"
        if kind in PPO_KINDS:
            return info["step"] % self.cfg.checkpoint.ppo_every == 0
        return False

    # --- metrics ------------------------------------------------------------------------------------------------
    def _metrics_logger(self, units_done: int) -> MetricsLogger:
        return metrics_logger(self.dir, units_done)

    def _record(self, logger, kind: str, info: dict, host_metrics: dict, extra: dict, wall_time: float) -> dict:
        """Log a unit's metrics (PPO updates, generations and section ends); returns them as plain floats."""
        values = scalars(host_metrics)
        if kind in LOGGED_KINDS:
            logger.log(kind, info["units_done"], logged_values(values, info, extra, wall_time))
        return values

    def _curve_loggers(self, logger) -> list[MetricsLogger]:
        """The loggers of the run's seeds, in the order of a learning-curve evaluation's leading axis."""
        return [logger]

    def _record_curve(self, logger, curve: LearningCurve, points: list, wall_time: float) -> None:
        """Log evaluated learning-curve points in each seed's metrics (a point a seed has already is not logged
        again: a group stopped between its seeds' metrics writes)."""
        loggers = self._curve_loggers(logger)
        for info, returns in points:
            for m, seed_returns in zip(loggers, np.asarray(returns).reshape(len(loggers), -1)):
                if info["units_done"] not in m.steps(CURVE_KIND):
                    m.log(CURVE_KIND, info["units_done"], {**curve.values(info, seed_returns), "wall_time": wall_time})

    # --- divergence ---------------------------------------------------------------------------------------------
    def _nonfinite(self, finite) -> str | None:
        """Whose PPO state is not finite ("" for the run's own; `finite`: the update's flag), or None."""
        return None if bool(np.all(finite)) else ""

    def _check_finite(self, host_metrics: dict, at: tuple[int, int, int], kind: str = "ppo") -> None:
        """Raise `Diverged` when the PPO update that started at `at` = (section, phase, step) flagged a non-finite
        loss, gradient or parameter (its metric `finite`, read with the others: no extra device read)."""
        finite = host_metrics.pop("finite", None)
        whose = None if finite is None else self._nonfinite(finite)
        if whose is None:
            return
        self.wait_for_saves()  # the checkpoints before it: on disk, or their write error raised instead
        schedule = self.ec.schedule
        section, _, step = at
        unit = schedule.units_done(*at) + 1
        kept = f" ({self.last_checkpoint.name})" if self.last_checkpoint else ""
        which = "beta_NN's PPO" if kind == "low_ppo" else "PPO"
        raise Diverged(f"{self.dir}: training diverged: non-finite {which} loss, gradient or parameters{whose} in the "
                       f"update at section {section + 1}/{schedule.sections} {kind} step {step} (unit {unit}/"
                       f"{schedule.units_total}); it is not checkpointed: the newest checkpoint{kept} is the last "
                       f"finite state")

    # --- the loop -----------------------------------------------------------------------------------------------
    def train(self, state: EvoState | None = None, executor: Executor | None = None,
              progress: Callable[[dict], None] | None = None,
              should_stop: Callable[[], int | None] | None = None) -> EvoState:
        """Run (or continue) to the end, checkpointing and logging as configured; the heavy units run on
        `executor` (default: in this process). `progress(info)` sees every unit. `should_stop()` is asked before
        each unit: a signal number (not None) stops the run there, its state checkpointed, with `Interrupted`.

        Returns only after the background compiles it started have finished (a process must not exit while XLA
        compiles in a thread), except when `Interrupted`: a process stopping within a grace period ends without
        waiting for them (evoctl.training.stop.flush_and_exit)."""
        executor = InProcessExecutor(self.units) if executor is None else executor
        # This process's units compile in the background: the ES ones while the PPO phase runs.
        local = executor.local_units
        self.units.compile_in_background(init=state is None, ppo=PPO_UNIT in local, evaluate=EVALUATE_UNIT in local,
                                         low=LOW_PPO_UNIT in local,
                                         curve_episodes=self.cfg.eval.curve_episodes if self.cfg.eval.every else 0)
        try:
            state = self._train(state, executor, progress, should_stop)
        except Interrupted:
            raise
        except BaseException:
            self.units.wait_for_compiles()
            raise
        self.units.wait_for_compiles()
        return state

    def _train(self, state, executor: Executor, progress, should_stop) -> EvoState:
        start = time.monotonic()
        wall = lambda: self.wall_before + time.monotonic() - start
        stop = should_stop if should_stop is not None else (lambda: None)
        schedule = self.ec.schedule
        saved = None  # units_done of the newest state handed to the writer
        if state is None:
            if (signum := stop()) is not None:
                raise Interrupted(signum, 0, schedule.units_total)
            state = self.units.init()
            self.save_in_background(state, 0.0)
            saved = 0
        info = self.progress(state)
        metrics = self._metrics_logger(info["units_done"])
        curve = LearningCurve(self.cfg, self.units, metrics.steps(CURVE_KIND))
        curve.dispatch(state, info)
        try:
            while info["phase"] != PHASE_NAMES[DONE]:
                if (signum := stop()) is not None:
                    if saved != info["units_done"]:
                        self.save_in_background(state, wall())
                    self._record_curve(metrics, curve, curve.drain(), wall())
                    self.wait_for_saves()
                    raise Interrupted(signum, info["units_done"], info["units_total"], self.last_checkpoint)
                at = (info["section"], PHASE_OF_NAME[info["phase"]], info["step"])
                state, kind, unit_metrics = advance(self.units, state, executor, at)
                # One transfer a unit for the counters, the metrics and the learning curve's returns together.
                info, (host_metrics, curve_returns) = read_progress(self.ec.schedule, state,
                                                                    (unit_metrics, curve.in_flight()))
                host_metrics = dict(host_metrics)
                if kind in PPO_KINDS:
                    self._check_finite(host_metrics, at, kind)
                extra = executor.metrics() if kind in ("es", "rho_es") else {}
                values = self._record(metrics, kind, info, host_metrics, extra, wall())
                self._record_curve(metrics, curve, curve.take(curve_returns), wall())
                curve.dispatch(state, info)  # runs on the device after this unit; read with the next one
                if self._should_checkpoint(info, kind):
                    self.save_in_background(state, wall())
                    saved = info["units_done"]
                    metrics.flush()
                if progress is not None:
                    progress({**info, "kind": kind, "metrics": values, "wall_time": wall()})
        except BaseException:
            self._close_after_error(metrics)
            raise
        try:
            self._record_curve(metrics, curve, curve.drain(), wall())
            self.wait_for_saves()
        finally:
            metrics.close()
        return state

    def _close_after_error(self, metrics) -> None:
        """The pending checkpoint written and the metrics closed, while an error ends the run: a second error here
        (the same full disk) is logged, not raised over the first."""
        for finish in (self.wait_for_saves, metrics.close):
            try:
                finish()
            except Exception as err:  # noqa: BLE001 - the error already raised is the one to report
                log.warning("while stopping: %s", " ".join(str(err).split()))
