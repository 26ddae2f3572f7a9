"""A run directory on disk, and opening one at its newest valid checkpoint (training resumes from it; evaluation
and reports read it).

RUN_DIR/
  config.yaml                 the fully resolved config (also inside every checkpoint's metadata)
  checkpoints/ckpt-*.parquet  the whole training state (evoctl.io.checkpoint), newest `checkpoint.keep` + best
  metrics.parquet, tb/        per PPO update and per generation (evoctl.io.metrics)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import yaml

from evoctl.config import Config, from_dict
from evoctl.io.checkpoint import CheckpointManager, read_metadata
from evoctl.learn.evocontrol import EvoControl, EvoState
from evoctl.runtime.units import units_for

FORMAT = "evoctl-run/1"


class RunDirError(ValueError):
    """A run directory that cannot be used as asked (one line, shown to the user)."""


def check_new(run_dir: str | Path) -> Path:
    """The run directory a new run may use (absent or empty), else RunDirError; creates nothing."""
    d = Path(run_dir)
    if d.exists() and any(d.iterdir()):
        raise RunDirError(f"{d}: run directory is not empty; use `evoctl resume {d}` or choose another --run-dir")
    return d


def create(run_dir: str | Path, cfg: Config) -> Path:
    """A new run directory holding `cfg` as config.yaml."""
    d = check_new(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    return d


def read_config(run_dir: Path) -> Config:
    """The config of the newest checkpoint that has a readable one, else config.yaml."""
    for path in reversed(CheckpointManager(run_dir, keep=1).list()):
        try:
            return from_dict(read_metadata(path)["config"])
        except Exception:  # noqa: BLE001 - a bad file is reported when the state is loaded
            continue
    if not (run_dir / "config.yaml").is_file():
        raise RunDirError(f"{run_dir}: not an evoctl run directory (no config.yaml, no checkpoint)")
    return from_dict(yaml.safe_load((run_dir / "config.yaml").read_text()))


@dataclass(frozen=True)
class OpenedRun:
    dir: Path
    cfg: Config
    ec: EvoControl
    state: EvoState | None  # None: no valid checkpoint yet
    warnings: list[str]  # checkpoints passed over, and why
    wall_before: float  # training wall time up to `state`
    checkpoint: Path | None  # the file `state` came from


def open_run(run_dir: str | Path) -> OpenedRun:
    """A run at its newest valid checkpoint (older ones are tried in turn when the newest is damaged)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise RunDirError(f"{d}: no such run directory")
    cfg = read_config(d)
    if cfg.seeds is not None:
        seeds = ", ".join(str(d / f"s{s}") for s in cfg.seeds)
        raise RunDirError(f"{d}: a group of {len(cfg.seeds)} seeds; each is a run of its own: {seeds}")
    units = units_for(cfg)
    ec = units.ec
    loaded, warnings = CheckpointManager(d, keep=1).latest_valid({"state": units.state_shapes()})
    if loaded is None:
        return OpenedRun(d, cfg, ec, None, warnings, 0.0, None)
    state = jax.tree_util.tree_map(jax.numpy.asarray, loaded.groups["state"])
    wall = float(loaded.metadata.get("progress", {}).get("wall_time", 0.0))
    return OpenedRun(d, cfg, ec, state, warnings, wall, loaded.path)
