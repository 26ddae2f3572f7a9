"""A run directory on disk, and opening one at its newest valid checkpoint (training resumes from it; evaluation
and reports read it).

RUN_DIR/
  config.yaml                 the fully resolved config (also inside every checkpoint's metadata; rewritten when the
                              run continues with other settings of the keys that cannot change results)
  checkpoints/ckpt-*.parquet  the whole training state (evoctl.io.checkpoint), newest `checkpoint.keep` + best
  metrics.parquet, tb/        per PPO update and per generation (evoctl.io.metrics)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import jax
import yaml

from evoctl.config import RESULT_FREE, Config, from_dict, result_differences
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
    write_config(d, cfg)
    return d


def write_config(run_dir: Path, cfg: Config) -> None:
    """`cfg` as the run's config.yaml (replaced whole: a reader never sees half of it)."""
    tmp = run_dir / ".config.yaml.tmp"
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    os.replace(tmp, run_dir / "config.yaml")


def _differences(run_dir: Path, there: Config, here: Config, keys: list[str]) -> str:
    a, b = there.model_dump(mode="json"), here.model_dump(mode="json")

    def value(data, key):
        for part in key.split("."):
            data = data[part]
        return yaml.safe_dump([data], default_flow_style=True).strip()[1:-1]

    shown = "; ".join(f"{k}: {value(a, k)} there, {value(b, k)} here" for k in keys[:3])
    more = f"; and {len(keys) - 3} more" if len(keys) > 3 else ""
    return f"{run_dir}: holds a run of another config ({shown}{more})"


def is_continued_by(run_dir: str | Path, cfg: Config) -> bool:
    """Whether `evoctl train` of `cfg` with `run_dir` continues the run there: False where a new run may start
    (`run_dir` absent or empty), True where it holds a run of the same config (keys that cannot change results,
    `config.RESULT_FREE`, aside); RunDirError where it holds anything else."""
    d = Path(run_dir)
    if not d.exists() or not any(d.iterdir()):
        return False
    if not (d / "config.yaml").is_file() and not CheckpointManager(d, keep=1).list():
        raise RunDirError(f"{d}: run directory is not empty and holds no evoctl run; choose another --run-dir")
    there = read_config(d)
    differ = result_differences(there, cfg)
    if differ:
        raise RunDirError(_differences(d, there, cfg, differ) + "; choose another --run-dir, or continue it as it "
                          f"was with `evoctl resume {d}`")
    return True


def continue_with(run_dir: Path, cfg: Config, settings: Config | None) -> Config:
    """The config the run of `cfg` in `run_dir` continues with: `settings` where given, which may differ from `cfg`
    only in keys that cannot change results (`config.RESULT_FREE`; RunDirError naming any other). config.yaml is
    rewritten to say so."""
    if settings is None or settings == cfg:
        return cfg
    differ = result_differences(cfg, settings)
    if differ:
        raise RunDirError(_differences(run_dir, cfg, settings, differ) + "; only "
                          + ", ".join(f"{k}.*" for k in RESULT_FREE) + " may change when a run continues")
    write_config(run_dir, settings)
    return settings


def read_config(run_dir: Path) -> Config:
    """The config of the newest checkpoint that has a readable one, else config.yaml."""
    for path in reversed(CheckpointManager(run_dir, keep=1).list()):
        try:
            return from_dict(read_metadata(path)["config"])
        except Exception:  # noqa: BLE001 - a bad file is reported when the state is loaded
            continue
    if not (run_dir / "config.yaml").is_file():
        raise RunDirError(f"{run_dir}: not an evoctl run directory (no config.yaml, no checkpoint)")
    try:
        data = yaml.safe_load((run_dir / "config.yaml").read_text())
    except yaml.YAMLError as err:
        raise RunDirError(f"{run_dir / 'config.yaml'}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise RunDirError(f"{run_dir / 'config.yaml'}: expected a mapping of config keys")
    return from_dict(data)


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
