"""One run's evaluation for the report, cached in RUN_DIR/eval.json.

The run's newest valid checkpoint is evaluated with the appendix H protocol (`evaluate.evaluate_returns`:
`eval.episodes` episodes of the evaluation seed) and one evaluation episode is recorded (`evaluate.trace`).
Returns are keyed by (checkpoint file name, episodes, evaluation seed) and traces by (checkpoint file name,
evaluation seed), so writing a report again evaluates a run only when it has a newer checkpoint or other episodes
are asked for; a cache hit does not even build the environment.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evoctl.config import from_stored
from evoctl.eval import evaluate
from evoctl.eval.stats import ci95
from evoctl.io.checkpoint import CheckpointManager, read_metadata
from evoctl.learn.schedule import read_progress
from evoctl.rundir import open_run

log = logging.getLogger(__name__)

EVAL_FILE = "eval.json"
EVAL_FORMAT = "evoctl-eval/1"


@dataclass
class RunEval:
    run_dir: Path
    cfg: Any
    checkpoint: str  # file name of the evaluated checkpoint
    episodes: int
    eval_seed: int
    returns: np.ndarray
    progress: dict
    trace: dict | None  # a recorded evaluation episode (`trace_record`), None when not asked for
    cached: bool  # read back from eval.json, not evaluated now

    @property
    def finished(self) -> bool:
        return self.progress.get("phase") == "done"


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` so that a reader finds the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _eval_key(checkpoint: str, episodes: int, seed: int) -> str:
    return f"{checkpoint}|episodes={int(episodes)}|seed={int(seed)}"


def _trace_key(checkpoint: str, seed: int) -> str:
    return f"{checkpoint}|seed={int(seed)}"


def load_eval_cache(run_dir: Path) -> dict:
    """RUN_DIR/eval.json, or an empty cache where it is missing, unreadable or of another format."""
    path = Path(run_dir) / EVAL_FILE
    empty = {"format": EVAL_FORMAT, "evaluations": {}, "traces": {}}
    if not path.is_file():
        return empty
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        log.warning("%s: unreadable evaluation cache, re-evaluating", path)
        return empty
    if not isinstance(data, dict) or data.get("format") != EVAL_FORMAT:
        return empty
    data.setdefault("evaluations", {})
    data.setdefault("traces", {})
    return data


def _save_eval_cache(run_dir: Path, cache: dict) -> None:
    atomic_write_text(Path(run_dir) / EVAL_FILE, json.dumps(cache))


def _peek(run_dir: Path):
    """(config, newest checkpoint file name) without building the environment; (None, None) if unknown."""
    if not (Path(run_dir) / "checkpoints").is_dir():
        return None, None  # (CheckpointManager would create the folder)
    ckpts = CheckpointManager(run_dir, keep=1).list()
    if not ckpts:
        return None, None
    try:
        return from_stored(read_metadata(ckpts[-1])["config"]), ckpts[-1].name
    except Exception:  # noqa: BLE001 - a bad newest file: the full open below reports it
        return None, None


def _goal_angle(env, obs0: np.ndarray) -> float | None:
    """The goal angle plotted beside q; None for an env without one goal angle (the Brax suite)."""
    goal_angle = getattr(env, "goal_angle", None)
    return None if goal_angle is None else float(goal_angle(obs0))


def trace_record(ec, state, seed: int) -> dict:
    """The first evaluation episode as JSON-ready lists, cut to the steps before the episode ended."""
    tr = evaluate.trace(ec, state, seed)
    env = ec.bilevel.env
    active = np.asarray(tr["active"]).astype(bool)
    j = env.joints
    return {
        "seed": int(seed),
        "law": ec.bilevel.law,
        "dt": float(ec.bilevel.dt),
        "goal": _goal_angle(env, np.asarray(tr["high_level_obs"])[0]),
        "pos_low": [float(x) for x in j.pos_low],
        "pos_high": [float(x) for x in j.pos_high],
        "q": np.asarray(tr["q"])[active].tolist(),
        "target": np.asarray(tr["target"])[active].tolist(),
        "u": np.asarray(tr["u"])[active].tolist(),
        "reward": np.asarray(tr["reward"])[active].tolist(),
        "high_level_action": np.asarray(tr["high_level_action"]).tolist(),
    }


def evaluate_run(run_dir: Path, episodes: int | None = None, eval_seed: int | None = None,
                 want_trace: bool = True) -> tuple[RunEval | None, list[str]]:
    """Evaluate one run's newest valid checkpoint (cached in RUN_DIR/eval.json). Returns (result or None, notes);
    `episodes` and `eval_seed` default to the run's `eval` section."""
    run_dir = Path(run_dir)
    notes: list[str] = []
    cache = load_eval_cache(run_dir)
    cfg, ckpt = _peek(run_dir)
    if cfg is not None:
        n = int(episodes or cfg.eval.episodes)
        seed = int(cfg.eval.seed if eval_seed is None else eval_seed)
        hit = cache["evaluations"].get(_eval_key(ckpt, n, seed))
        tr = cache["traces"].get(_trace_key(ckpt, seed))
        if hit is not None and (tr is not None or not want_trace):
            return RunEval(run_dir, cfg, ckpt, n, seed, np.asarray(hit["returns"], np.float64),
                           hit.get("progress", {}), tr, True), notes

    opened = open_run(run_dir)
    notes.extend(f"{run_dir}: {w}" for w in opened.warnings)
    if opened.state is None:
        notes.append(f"{run_dir}: no valid checkpoint; left out of the report")
        return None, notes
    ec, state, cfg = opened.ec, opened.state, opened.cfg
    ckpt = opened.checkpoint.name
    n = int(episodes or cfg.eval.episodes)
    seed = int(cfg.eval.seed if eval_seed is None else eval_seed)
    key, tkey = _eval_key(ckpt, n, seed), _trace_key(ckpt, seed)
    hit = cache["evaluations"].get(key)
    cached = hit is not None
    dirty = False
    if hit is None:
        returns = evaluate.evaluate_returns(ec, state, n, seed)
        hit = {
            "checkpoint": ckpt,
            "episodes": n,
            "eval_seed": seed,
            "progress": read_progress(ec.schedule, state)[0],
            "mean_return": float(np.mean(returns)),
            "ci95": ci95(returns),
            "returns": [float(r) for r in returns],
        }
        cache["evaluations"][key] = hit
        dirty = True
    tr = cache["traces"].get(tkey)
    if tr is None and want_trace:
        tr = trace_record(ec, state, seed)
        cache["traces"][tkey] = tr
        dirty = True
    if dirty:
        try:
            _save_eval_cache(run_dir, cache)
        except OSError as e:  # a read-only run directory still gets a report
            notes.append(f"{run_dir}: could not write {EVAL_FILE} ({e})")
    return RunEval(run_dir, cfg, ckpt, n, seed, np.asarray(hit["returns"], np.float64), hit.get("progress", {}),
                   tr, cached), notes
