"""One run's evaluation for the report and `evoctl eval`, cached in RUN_DIR/eval.json.

The run's newest valid checkpoint is evaluated with the appendix H protocol (`evaluate.evaluate_returns`:
`eval.episodes` episodes of the evaluation seed) and one evaluation episode is recorded (`evaluate.trace`).
Returns are keyed by (checkpoint file name, episodes, evaluation seed) and traces by (checkpoint file name,
evaluation seed), so writing a report again evaluates a run only when it has a newer checkpoint or other episodes
are asked for; a cache hit does not even build the environment. A high level other than the trained rho
(`evoctl eval --rho random|zero`, appendix J.10) adds `|rho=<rho>` to both keys and an alpha other than the
config's `eval.final_alpha` adds `|final_alpha=<alpha>`, so the three high levels and both alphas never mix; the
trained rho at the config's alpha keeps the plain key.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evoctl.config import from_stored
from evoctl.eval import evaluate
from evoctl.eval.replay import frame_stride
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
    rho_traces: dict = field(default_factory=dict)  # EvoControl: the same episode under rho `random` / `zero`

    @property
    def finished(self) -> bool:
        return self.progress.get("phase") == "done"


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` so that a reader finds the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _variant(cfg, rho: str, final_alpha: str | None) -> str:
    """The key's part for a high level other than the trained rho and an alpha other than the config's."""
    alpha = final_alpha or cfg.eval.final_alpha
    return ("" if rho == "trained" else f"|rho={rho}") + (
        "" if alpha == cfg.eval.final_alpha else f"|final_alpha={alpha}")


def _eval_key(cfg, checkpoint: str, episodes: int, seed: int, rho: str = "trained",
              final_alpha: str | None = None) -> str:
    return f"{checkpoint}|episodes={int(episodes)}|seed={int(seed)}" + _variant(cfg, rho, final_alpha)


def _trace_key(cfg, checkpoint: str, seed: int, rho: str = "trained", final_alpha: str | None = None) -> str:
    return f"{checkpoint}|seed={int(seed)}" + _variant(cfg, rho, final_alpha)


def traced_rhos(cfg) -> tuple[str, ...]:
    """The high levels the report records an episode under: an EvoControl run's J.10 ablations beside rho."""
    return ("trained", "random", "zero") if cfg.method == "evocontrol" else ("trained",)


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


def trace_record(ec, state, seed: int, rho: str = "trained", final_alpha: str | None = None) -> dict:
    """The first evaluation episode as JSON-ready lists, cut to the steps before the episode ended; every
    coordinate (`qpos`) only every `qpos_stride` steps (`replay.frame_stride`): what a replay shows."""
    tr = evaluate.trace(ec, state, seed, final_alpha, rho)
    env = ec.bilevel.env
    active = np.asarray(tr["active"]).astype(bool)
    j = env.joints
    stride = frame_stride(ec.bilevel.dt)
    return {
        "seed": int(seed),
        "rho": rho,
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
        "qpos_stride": stride,
        "qpos": np.asarray(tr["qpos"])[active][::stride].tolist(),
    }


class EvalCache:
    """RUN_DIR/eval.json while one process uses it: entries read back, or evaluated and added; `save` writes it
    back when anything was added."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.data = load_eval_cache(self.run_dir)
        self.dirty = False

    def find_returns(self, cfg, checkpoint: str, episodes: int, seed: int, rho: str = "trained",
                     final_alpha: str | None = None) -> dict | None:
        return self.data["evaluations"].get(_eval_key(cfg, checkpoint, episodes, seed, rho, final_alpha))

    def find_trace(self, cfg, checkpoint: str, seed: int, rho: str = "trained",
                   final_alpha: str | None = None) -> dict | None:
        tr = self.data["traces"].get(_trace_key(cfg, checkpoint, seed, rho, final_alpha))
        return tr if tr is not None and "qpos" in tr else None  # (older records have no replay frames)

    def returns(self, ec, state, checkpoint: str, episodes: int, seed: int, rho: str = "trained",
                final_alpha: str | None = None) -> tuple[dict, bool]:
        """(the entry of these returns, whether it was read back rather than evaluated now)."""
        hit = self.find_returns(ec.cfg, checkpoint, episodes, seed, rho, final_alpha)
        if hit is not None:
            return hit, True
        returns = evaluate.evaluate_returns(ec, state, episodes, seed, final_alpha=final_alpha, rho=rho)
        returns = returns.astype(np.float64)  # the statistics of what is stored, as a reader recomputes them
        hit = {
            "checkpoint": checkpoint,
            "episodes": int(episodes),
            "eval_seed": int(seed),
            "rho": rho,
            "final_alpha": final_alpha or ec.cfg.eval.final_alpha,
            "progress": read_progress(ec.schedule, state)[0],
            "mean_return": float(np.mean(returns)),
            "ci95": ci95(returns),
            "returns": [float(r) for r in returns],
        }
        self.data["evaluations"][_eval_key(ec.cfg, checkpoint, episodes, seed, rho, final_alpha)] = hit
        self.dirty = True
        return hit, False

    def trace(self, ec, state, checkpoint: str, seed: int, rho: str = "trained",
              final_alpha: str | None = None) -> dict:
        tr = self.find_trace(ec.cfg, checkpoint, seed, rho, final_alpha)
        if tr is None:
            tr = trace_record(ec, state, seed, rho, final_alpha)
            self.data["traces"][_trace_key(ec.cfg, checkpoint, seed, rho, final_alpha)] = tr
            self.dirty = True
        return tr

    def save(self) -> str | None:
        """Write eval.json if anything was added; a note (not an error) where it cannot be written: a read-only
        run directory is still evaluated."""
        if not self.dirty:
            return None
        try:
            _save_eval_cache(self.run_dir, self.data)
        except OSError as e:
            return f"{self.run_dir}: could not write {EVAL_FILE} ({e})"
        self.dirty = False
        return None


def evaluate_run(run_dir: Path, episodes: int | None = None, eval_seed: int | None = None,
                 want_trace: bool = True) -> tuple[RunEval | None, list[str]]:
    """Evaluate one run's newest valid checkpoint (cached in RUN_DIR/eval.json). Returns (result or None, notes);
    `episodes` and `eval_seed` default to the run's `eval` section. With `want_trace`, the first evaluation episode
    is recorded too, for an EvoControl run also under rho `random` and `zero` (`traced_rhos`)."""
    run_dir = Path(run_dir)
    notes: list[str] = []
    cache = EvalCache(run_dir)
    cfg, ckpt = _peek(run_dir)
    if cfg is not None:
        n = int(episodes or cfg.eval.episodes)
        seed = int(cfg.eval.seed if eval_seed is None else eval_seed)
        hit = cache.find_returns(cfg, ckpt, n, seed)
        traces = {rho: cache.find_trace(cfg, ckpt, seed, rho) for rho in (traced_rhos(cfg) if want_trace else ())}
        if hit is not None and all(tr is not None for tr in traces.values()):
            return _run_eval(run_dir, cfg, ckpt, n, seed, hit, traces, want_trace, True), notes

    opened = open_run(run_dir)
    notes.extend(f"{run_dir}: {w}" for w in opened.warnings)
    if opened.state is None:
        notes.append(f"{run_dir}: no valid checkpoint; left out of the report")
        return None, notes
    ec, state, cfg = opened.ec, opened.state, opened.cfg
    ckpt = opened.checkpoint.name
    n = int(episodes or cfg.eval.episodes)
    seed = int(cfg.eval.seed if eval_seed is None else eval_seed)
    hit, cached = cache.returns(ec, state, ckpt, n, seed)
    traces = {rho: cache.trace(ec, state, ckpt, seed, rho) for rho in (traced_rhos(cfg) if want_trace else ())}
    note = cache.save()
    if note:
        notes.append(note)
    return _run_eval(run_dir, cfg, ckpt, n, seed, hit, traces, want_trace, cached), notes


def _run_eval(run_dir, cfg, ckpt, n, seed, hit: dict, traces: dict, want_trace: bool, cached: bool) -> RunEval:
    rho_traces = {rho: tr for rho, tr in traces.items() if rho != "trained"}
    return RunEval(run_dir, cfg, ckpt, n, seed, np.asarray(hit["returns"], np.float64), hit.get("progress", {}),
                   traces.get("trained") if want_trace else None, cached, rho_traces)
