"""Several training seeds in one run: one process steps them together (evoctl.learn.seeds), and each seed keeps an
ordinary run directory of its own.

RUN_DIR/
  config.yaml   the group's config (its `seeds` list)
  s<seed>/      one ordinary run directory per seed (evoctl.rundir): its config (seed = that seed, no seeds list),
                checkpoints and metrics, so `evoctl eval`, `report` and the checkpoint readers work on a seed alone

A group checkpoint is each seed's checkpoint of the same unit. A group resumes from the newest unit every seed has
a valid checkpoint of (a run stopped while writing them has one seed ahead), so each seed keeps at least two.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from evoctl import rundir
from evoctl.config import Config
from evoctl.io.checkpoint import CheckpointError, CheckpointManager, load_checkpoint, read_metadata
from evoctl.io.metrics import MetricsLogger
from evoctl.learn.evocontrol import EvoState
from evoctl.learn.seeds import seed_state, stack
from evoctl.training.run import Run, logged_values, metrics_logger, scalars
from evoctl.training.machine import LOGGED_KINDS


def seed_dir(run_dir: Path, seed: int) -> Path:
    return Path(run_dir) / f"s{seed}"


def is_group(run_dir: str | Path) -> bool:
    """Whether `run_dir` holds a group of seeds (its config has a seeds list)."""
    path = Path(run_dir) / "config.yaml"
    try:
        return rundir.read_config(Path(run_dir)).seeds is not None if path.is_file() else False
    except Exception:  # noqa: BLE001 - not a readable group: opened as a single run, which says what is wrong
        return False


class _SeedLoggers:
    """The group's metrics: one logger per seed, in step."""

    def __init__(self, loggers: list[MetricsLogger]):
        self.loggers = loggers

    def steps(self, kind: str) -> set[int]:
        """The steps every seed has rows of `kind` at."""
        return set.intersection(*(m.steps(kind) for m in self.loggers))

    def flush(self) -> None:
        for m in self.loggers:
            m.flush()

    def close(self) -> None:
        for m in self.loggers:
            m.close()


class RunGroup(Run):
    def __init__(self, run_dir: str | Path, cfg: Config):
        self.seeds = tuple(cfg.seeds)
        self.seed_cfgs = [cfg.seed_config(s) for s in self.seeds]
        super().__init__(run_dir, cfg)

    def _checkpoint_manager(self) -> CheckpointManager:
        keep = max(self.cfg.checkpoint.keep, 2)
        self.seed_checkpoints = [CheckpointManager(seed_dir(self.dir, s), keep=keep) for s in self.seeds]
        return self.seed_checkpoints[0]

    @classmethod
    def create(cls, run_dir: str | Path, cfg: Config) -> "RunGroup":
        d = rundir.create(run_dir, cfg)
        for s in cfg.seeds:
            rundir.create(seed_dir(d, s), cfg.seed_config(s))
        return cls(d, cfg)

    @classmethod
    def open(cls, run_dir: str | Path, settings: Config | None = None) -> tuple["RunGroup", EvoState | None, list[str]]:
        """The group at the newest unit every seed has a valid checkpoint of; (group, state or None, warnings).
        `settings`: as `Run.open`'s."""
        d = Path(run_dir)
        cfg = rundir.continue_with(d, rundir.read_config(d), settings)
        if settings is not None:
            for s in cfg.seeds:
                rundir.continue_with(seed_dir(d, s), rundir.read_config(seed_dir(d, s)), cfg.seed_config(s))
        group = cls(d, cfg)
        template = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype),
                                          group.units.state_shapes())  # one seed's state
        files = [{m.counter_of(p): p for p in m.list()} for m in group.seed_checkpoints]
        warnings, rejected = [], []
        for counter in sorted(set.intersection(*(set(f) for f in files)), reverse=True):
            try:
                loaded = [load_checkpoint(f[counter], {"state": template}) for f in files]
            except CheckpointError as err:
                warnings.append(f"skipped unit {counter} of the group: {err}")
                rejected.append(err)
                group.rejected = tuple(rejected)
                continue
            states = [jax.tree_util.tree_map(jax.numpy.asarray, groups["state"]) for groups, _ in loaded]
            meta = read_metadata(files[0][counter])
            group.wall_before = float(meta.get("progress", {}).get("wall_time", 0.0))
            return group, stack(states), warnings
        return group, None, warnings

    def _checkpoint_targets(self, host: EvoState) -> list[tuple[Config, CheckpointManager, EvoState]]:
        return [(cfg, manager, seed_state(host, i))
                for i, (cfg, manager) in enumerate(zip(self.seed_cfgs, self.seed_checkpoints))]

    def _nonfinite(self, finite) -> str | None:
        bad = [s for s, ok in zip(self.seeds, np.asarray(finite).reshape(-1)) if not ok]
        if not bad:
            return None
        return f" of seed{'s' if len(bad) > 1 else ''} {', '.join(str(s) for s in bad)} of the group"

    def _metrics_logger(self, units_done: int) -> _SeedLoggers:
        return _SeedLoggers([metrics_logger(seed_dir(self.dir, s), units_done) for s in self.seeds])

    def _curve_loggers(self, logger: _SeedLoggers) -> list[MetricsLogger]:
        return logger.loggers

    def _record(self, logger: _SeedLoggers, kind: str, info: dict, host_metrics: dict, extra: dict,
                wall_time: float) -> dict:
        """Each seed's metrics in its own run directory; returns their mean over the seeds (for progress)."""
        per_seed = [scalars(seed_state(host_metrics, i)) for i in range(len(self.seeds))]
        if kind in LOGGED_KINDS:
            for values, m in zip(per_seed, logger.loggers):
                m.log(kind, info["units_done"], logged_values(values, info, extra, wall_time))
        shared = set.intersection(*(set(v) for v in per_seed)) if per_seed else set()
        return {k: float(np.mean([v[k] for v in per_seed])) for k in shared}


def open_training_run(run_dir: str | Path, settings: Config | None = None) -> tuple[Run, EvoState | None, list[str]]:
    """A run or a group of seeds, at its newest valid checkpoint: (run, state or None, warnings). `settings`: the
    config to continue with (`Run.open`)."""
    return (RunGroup if is_group(run_dir) else Run).open(run_dir, settings)
