"""`evoctl report`: the paper's tables (3-5) and figures (2, 3-12, 13-25) over a set of finished runs.

For every run directory the newest valid checkpoint is evaluated with the appendix H protocol (`evaluate_returns`:
`eval.episodes` episodes of the evaluation seed) and one evaluation episode is recorded (`trace`). Both are cached
in ``RUN_DIR/eval.json``, keyed by (checkpoint file name, episodes, evaluation seed), so writing the report again
re-evaluates nothing (and does not even build the environment) unless a run has a newer checkpoint.

Runs are grouped by (env, Kp, method, variant); a group pools the returns of all its training seeds x episodes.
The direct-torque methods and `random` do not use Kp, so they form one group per environment that appears in the
table of every Kp (as in Table 5).

Normalised score R (section 5, appendix H): per environment, 0 = the `random` method's mean return and 100 = the
mean return of the best non-EvoControl baseline (every method other than `evocontrol` and `random`). Every return
is normalised, then the group's mean and 95 % CI (`ci95`) are taken over the pooled normalised returns. The
reference points are taken over the whole environment, all Kp settings together: in Table 5 only one Kp column
reaches 100 and the torque baselines score the same in every column (`per_kp=True` normalises each Kp alone).
Without a `random` run or a baseline run in an environment the tables give raw mean returns and say so.

Output (file names depend only on env / Kp / method / variant):
  OUT/report.md, OUT/report.json
  OUT/plots/learning_curves_<env>[_kp<Kp>].png     training returns vs rho steps, one line per group (seed mean)
  OUT/plots/state_visitation_<env>[_kp<Kp>].png    histogram of q over the recorded evaluation episodes
  OUT/plots/trajectory_<env>[_kp<Kp>]_<method>[_<variant>].png  a_k, q, goal, u_t, r_t of one episode (no Kp
      in the name for the Kp-free methods)
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evoctl.eval.evaluate import ci95, normalized_score

log = logging.getLogger(__name__)

EVAL_FILE = "eval.json"
EVAL_FORMAT = "evoctl-eval/1"
REPORT_FORMAT = "evoctl-report/1"
PLOTS_DIR = "plots"

# Rows in the order of Tables 3-5.
BASELINE_ORDER = ("pd_position", "pd_delta", "pd_velocity", "pd_int_velocity", "random", "torque_hf", "torque_lf")
VARIANT_ORDER = ("full_state", "residual_state", "target_proprio", "target", "learned_gains", "delta_position")
KP_FREE = ("random", "torque_hf", "torque_lf")  # methods whose low-level law ignores Kp
NOT_BASELINES = ("evocontrol", "random")

METHOD_LABELS = {
    "pd_position": "Fixed Cont. - PD Position",
    "pd_delta": "Fixed Cont. - PD Position Delta",
    "pd_velocity": "Fixed Cont. - PD Velocity",
    "pd_int_velocity": "Fixed Cont. - PD Int. Velocity",
    "random": "Fixed Cont. - Random",
}
VARIANT_LABELS = {
    "full_state": "Full State",
    "residual_state": "Residual State",
    "target_proprio": "Target + Proprio.",
    "target": "Target",
    "learned_gains": "Learned Gains",
    "delta_position": "Delta Position",
}
ENV_LABELS = {"reacher1d": "Reacher 1D", "safety_reacher": "Safety Critical Reacher", "ant": "Ant",
              "halfcheetah": "HalfCheetah", "hopper": "Hopper", "humanoid": "Humanoid",
              "humanoidstandup": "HumanoidStandup", "inverted_pendulum": "InvertedPendulum",
              "inverted_double_pendulum": "InvertedDoublePendulum", "pusher": "Pusher", "reacher": "Reacher",
              "walker2d": "Walker2d"}  # the paper's names (Table 3)
POSITION_LAWS = ("position", "delta")  # laws whose target a_k is a joint angle (plotted with q and the goal)


# --- small helpers ------------------------------------------------------------------------------------------------
def _kp_key(kp) -> float | tuple[float, ...]:
    if isinstance(kp, (list, tuple)):
        vals = tuple(float(x) for x in kp)
        return vals[0] if len(set(vals)) == 1 else vals
    return float(kp)


def kp_text(kp) -> str:
    if kp is None:
        return "any"
    if isinstance(kp, tuple):
        return "[" + ", ".join(f"{x:g}" for x in kp) + "]"
    return f"{kp:g}"


def _kp_slug(kp) -> str:
    return "kp" + (kp_text(kp).strip("[]").replace(", ", "-") if kp is not None else "any")


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    if abs(x) >= 10**digits:
        return f"{x:.0f}"  # no scientific notation for large scores / returns
    return f"{x:.{digits}g}"


def _pm(mean: float | None, ci: float | None, digits: int = 3) -> str:
    if mean is None:
        return "n/a"
    return f"{_fmt(mean, digits)} ± {_fmt(ci, digits)}"


def group_key(cfg) -> tuple:
    """(env, kp, method, variant); kp is None for the methods that ignore it, variant None outside evocontrol."""
    kp = None if cfg.method in KP_FREE else _kp_key(cfg.control.kp)
    variant = cfg.variant if cfg.method == "evocontrol" else None
    return (cfg.env, kp, cfg.method, variant)


def method_label(method: str, variant: str | None, cfg=None) -> str:
    if method == "evocontrol":
        return f"EvoControl ({VARIANT_LABELS.get(variant, variant)})"
    if method in ("torque_hf", "torque_lf"):
        hz = float(cfg.control.hz) if cfg is not None else 500.0
        G = int(cfg.control.G) if cfg is not None else 16
        if method == "torque_hf":
            return f"Direct Torque Cont. - High Freq. ({hz:g}Hz)"
        return f"Direct Torque Cont. - Low Freq. ({hz / G:g}Hz)"
    return METHOD_LABELS.get(method, method)


def _row_order(method: str, variant: str | None) -> tuple:
    if method == "evocontrol":
        v = VARIANT_ORDER.index(variant) if variant in VARIANT_ORDER else len(VARIANT_ORDER)
        return (len(BASELINE_ORDER), v, str(variant))
    m = BASELINE_ORDER.index(method) if method in BASELINE_ORDER else len(BASELINE_ORDER) - 0.5
    return (m, 0, method)


def _kp_sort(kp) -> tuple:
    if kp is None:
        return (1, ())
    return (0, kp if isinstance(kp, tuple) else (kp,))


def _config_signature(cfg) -> str:
    """Everything but the training seed and the bookkeeping sections: runs of one group should agree on it."""
    d = cfg.model_dump(mode="json")
    for k in ("seed", "service", "checkpoint", "eval"):
        d.pop(k, None)
    if d.get("method") != "evocontrol":
        d.pop("variant", None)
        d.pop("es", None)
    if d.get("method") in KP_FREE:
        d.get("control", {}).pop("kp", None)
        d.get("control", {}).pop("kd", None)
        d.get("control", {}).pop("damping_ratio", None)
    return json.dumps(d, sort_keys=True)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# --- per-run evaluation (cached) --------------------------------------------------------------------------------
def _eval_key(checkpoint: str, episodes: int, seed: int) -> str:
    return f"{checkpoint}|episodes={int(episodes)}|seed={int(seed)}"


def _trace_key(checkpoint: str, seed: int) -> str:
    return f"{checkpoint}|seed={int(seed)}"


def load_eval_cache(run_dir: Path) -> dict:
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
    _atomic_write_text(Path(run_dir) / EVAL_FILE, json.dumps(cache))


def _peek(run_dir: Path):
    """(config, newest checkpoint file name) without building the environment; (None, None) if unknown."""
    from evoctl.config import from_dict
    from evoctl.io.checkpoint import CheckpointManager, read_metadata

    if not (Path(run_dir) / "checkpoints").is_dir():
        return None, None  # (CheckpointManager would create the folder)
    ckpts = CheckpointManager(run_dir, keep=1).list()
    if not ckpts:
        return None, None
    try:
        return from_dict(read_metadata(ckpts[-1])["config"]), ckpts[-1].name
    except Exception:  # noqa: BLE001 - a bad newest file: the full open below reports it
        return None, None


def _goal_angle(env, obs0: np.ndarray) -> float | None:
    """The reachers' goal angle (plotted beside q); None for an env without one goal angle (the Brax suite)."""
    if env.name not in ("reacher1d", "safety_reacher"):
        return None
    goal = getattr(env, "goal", None)
    if isinstance(goal, (int, float)):
        return float(goal)  # safety_reacher: pi / 2
    offset = getattr(env, "_offset", None)
    phase = math.atan2(float(offset[1]), float(offset[0])) if offset is not None else 0.0
    # reacher1d: obs = [q, qdot, goal_x, goal_y], goal_xy = R(goal) @ tip offset
    g = math.atan2(float(obs0[3]), float(obs0[2])) - phase
    return float(math.atan2(math.sin(g), math.cos(g)))


def _trace_record(ec, state, seed: int) -> dict:
    from evoctl.eval.evaluate import trace

    tr = trace(ec, state, seed)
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


@dataclass
class RunEval:
    run_dir: Path
    cfg: Any
    checkpoint: str
    episodes: int
    eval_seed: int
    returns: np.ndarray
    progress: dict
    trace: dict | None
    cached: bool

    @property
    def finished(self) -> bool:
        return self.progress.get("phase") == "done"


def evaluate_run(run_dir: Path, episodes: int | None = None, eval_seed: int | None = None,
                 want_trace: bool = True) -> tuple[RunEval | None, list[str]]:
    """Evaluate one run's newest valid checkpoint (cached in RUN_DIR/eval.json). Returns (result or None, notes)."""
    from evoctl.eval.evaluate import evaluate_returns
    from evoctl.training import Run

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

    run, state, warnings = Run.open(run_dir)
    notes.extend(f"{run_dir}: {w}" for w in warnings)
    if state is None:
        notes.append(f"{run_dir}: no valid checkpoint; left out of the report")
        return None, notes
    listed = run.checkpoints.list()
    ckpt = listed[-(len(warnings) + 1)].name if len(warnings) < len(listed) else listed[-1].name
    cfg = run.cfg
    n = int(episodes or cfg.eval.episodes)
    seed = int(cfg.eval.seed if eval_seed is None else eval_seed)
    key, tkey = _eval_key(ckpt, n, seed), _trace_key(ckpt, seed)
    hit = cache["evaluations"].get(key)
    cached = hit is not None
    dirty = False
    if hit is None:
        returns = evaluate_returns(run.ec, state, n, seed)
        hit = {
            "checkpoint": ckpt,
            "episodes": n,
            "eval_seed": seed,
            "progress": run.ec.progress(state),
            "mean_return": float(np.mean(returns)),
            "ci95": ci95(returns),
            "returns": [float(r) for r in returns],
        }
        cache["evaluations"][key] = hit
        dirty = True
    tr = cache["traces"].get(tkey)
    if tr is None and want_trace:
        tr = _trace_record(run.ec, state, seed)
        cache["traces"][tkey] = tr
        dirty = True
    if dirty:
        try:
            _save_eval_cache(run_dir, cache)
        except OSError as e:  # a read-only run directory still gets a report
            notes.append(f"{run_dir}: could not write {EVAL_FILE} ({e})")
    return RunEval(run_dir, cfg, ckpt, n, seed, np.asarray(hit["returns"], np.float64), hit.get("progress", {}),
                   tr, cached), notes


# --- learning curves from metrics.parquet -----------------------------------------------------------------------
def learning_curve(run_dir: Path, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(rho steps, training return) per PPO update, from the ppo rows of metrics.parquet.

    rho steps after an update = PPO updates so far * num_envs * num_steps; for evocontrol a ppo row's step
    (units done) also counts the ES generations of earlier sections, which are subtracted. Updates in which no
    episode ended (their `returned_episode_return` is a placeholder 0) are dropped."""
    from evoctl.io.metrics import read_metrics

    rows: dict[int, dict[str, float]] = {}
    for r in read_metrics(run_dir, kind="ppo"):
        rows.setdefault(int(r["step"]), {})[r["name"]] = r["value"]
    gens = cfg.es.generations if cfg.method == "evocontrol" else 0
    per_update = cfg.ppo.num_envs * cfg.ppo.num_steps
    xs, ys = [], []
    for step in sorted(rows):
        v = rows[step]
        if "returned_episode_return" not in v or v.get("episodes", 1.0) <= 0:
            continue
        updates = step - int(v.get("section", 0.0)) * gens
        xs.append(updates * per_update)
        ys.append(v["returned_episode_return"])
    return np.asarray(xs, np.int64), np.asarray(ys, np.float64)


def _mean_curve(curves: list[tuple[np.ndarray, np.ndarray]]):
    """Mean (and min/max) over seeds at each rho step any seed reports."""
    by_x: dict[int, list[float]] = {}
    for xs, ys in curves:
        for x, y in zip(xs.tolist(), ys.tolist()):
            if np.isfinite(y):
                by_x.setdefault(int(x), []).append(float(y))
    xs = np.asarray(sorted(by_x), np.int64)
    vals = [by_x[int(x)] for x in xs]
    return (xs, np.asarray([np.mean(v) for v in vals]), np.asarray([np.min(v) for v in vals]),
            np.asarray([np.max(v) for v in vals]))


# --- groups and tables ------------------------------------------------------------------------------------------
@dataclass
class Group:
    env: str
    kp: Any
    method: str
    variant: str | None
    runs: list[RunEval] = field(default_factory=list)

    @property
    def key(self) -> tuple:
        return (self.env, self.kp, self.method, self.variant)

    @property
    def label(self) -> str:
        return method_label(self.method, self.variant, self.runs[0].cfg if self.runs else None)

    @property
    def returns(self) -> np.ndarray:
        return np.concatenate([r.returns for r in self.runs]) if self.runs else np.zeros((0,))

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def slug(self) -> str:
        return self.method + (f"_{self.variant}" if self.variant else "")

    @property
    def seeds(self) -> list[int]:
        return sorted({int(r.cfg.seed) for r in self.runs})


def normalize_returns(returns, random_return: float, best_return: float) -> np.ndarray:
    return np.asarray([normalized_score(float(r), random_return, best_return) for r in np.asarray(returns)],
                      np.float64)


def references(groups: list[Group]) -> dict:
    """The 0 and 100 points of the normalised score over `groups` (those of one environment)."""
    random = [g for g in groups if g.method == "random"]
    baselines = [g for g in groups if g.method not in NOT_BASELINES]
    ref: dict[str, Any] = {"normalized": bool(random and baselines)}
    if random:
        ref["random_return"] = float(np.mean(np.concatenate([g.returns for g in random])))
    if baselines:
        best = max(baselines, key=lambda g: g.mean_return)
        ref["best_baseline"] = {"method": best.method, "label": best.label, "kp": best.kp,
                                "mean_return": best.mean_return}
    if not random:
        ref["reason"] = "no `random` run"
    elif not baselines:
        ref["reason"] = "no non-EvoControl baseline run"
    return ref


def group_row(g: Group, ref: dict) -> dict:
    rets = g.returns
    row = {
        "label": g.label,
        "method": g.method,
        "variant": g.variant,
        "kp": g.kp if not isinstance(g.kp, tuple) else list(g.kp),
        "seeds": len(g.runs),
        "training_seeds": g.seeds,
        "episodes": int(rets.size),
        "mean_return": float(np.mean(rets)),
        "ci95": ci95(rets),
        "R": None,
        "R_ci95": None,
        "run_dirs": [str(r.run_dir) for r in g.runs],
        "checkpoints": [r.checkpoint for r in g.runs],
        "unfinished_runs": [str(r.run_dir) for r in g.runs if not r.finished],
    }
    if ref["normalized"]:
        lo, hi = ref["random_return"], ref["best_baseline"]["mean_return"]
        norm = normalize_returns(rets, lo, hi)
        # the score is affine in the return: the mean of the normalised returns is the normalised mean, computed
        # from the mean so that the two reference groups score exactly 0 and 100
        row["R"] = float(normalized_score(row["mean_return"], lo, hi))
        row["R_ci95"] = ci95(norm)
    return row


def _tables(groups: dict[tuple, Group], per_kp: bool) -> list[dict]:
    """One table per (env, Kp): its groups in Table 3-5 order and the normalisation it uses."""
    tables = []
    for env in sorted({g.env for g in groups.values()}):
        env_groups = [g for g in groups.values() if g.env == env]
        kps = sorted({g.kp for g in env_groups if g.kp is not None}, key=_kp_sort) or [None]
        for kp in kps:
            members = [g for g in env_groups if g.kp == kp or g.kp is None]
            members.sort(key=lambda g: _row_order(g.method, g.variant))
            ref = references(members if per_kp else env_groups)
            tables.append({"env": env, "kp": kp, "several_kp": len(kps) > 1, "groups": members, "ref": ref})
    return tables


def _table_title(t: dict) -> str:
    title = f"{ENV_LABELS.get(t['env'], t['env'])} (`{t['env']}`)"
    if t["kp"] is not None:
        title += f", K_p = {kp_text(t['kp'])}"
    return title


def _table_markdown(t: dict, rows: list[dict], per_kp: bool) -> str:
    ref = t["ref"]
    lines = [f"## {_table_title(t)}" + ("" if ref["normalized"] else " — raw mean returns (not normalised)"), ""]
    if ref["normalized"]:
        b = ref["best_baseline"]
        where = "this K_p" if per_kp else "this environment"
        best_kp = f", K_p = {kp_text(b['kp'])}" if b["kp"] is not None and (t["several_kp"] or per_kp) else ""
        lines.append(
            f"R: normalised return over {where}: 0 = {METHOD_LABELS['random']} (mean return "
            f"{_fmt(ref['random_return'], 4)}), 100 = best non-EvoControl baseline, {b['label']}{best_kp} "
            f"(mean return {_fmt(b['mean_return'], 4)}). ± = 95 % CI over training seeds x evaluation episodes."
        )
        r_head = "R ↑"
    else:
        lines.append(f"Not normalised ({ref['reason']} in this environment): the R column is empty; compare the "
                     "mean returns. ± = 95 % CI over training seeds x evaluation episodes.")
        r_head = f"R ↑ (n/a: {ref['reason']})"
    lines += [
        "",
        f"| Same PPO high-level alg. ρ with a low-level policy β of | {r_head} | mean return | seeds | episodes |",
        "|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        unfinished = " (unfinished)" if row["unfinished_runs"] else ""
        lines.append(f"| {row['label']}{unfinished} | {_pm(row['R'], row['R_ci95'])} | "
                     f"{_fmt(row['mean_return'], 4)} ± {_fmt(row['ci95'])} | {row['seeds']} | {row['episodes']} |")
    return "\n".join(lines) + "\n"


# --- plots --------------------------------------------------------------------------------------------------------
def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, format="png", bbox_inches="tight")
    os.replace(tmp, path)
    return path


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def plot_learning_curves(t: dict, path: Path) -> Path:
    from evoctl.io.metrics import MetricsError

    fig = _figure(8, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    groups = t["groups"]
    for g, color in zip(groups, _colors(len(groups))):
        if g.method == "random":
            ax.axhline(g.mean_return, color=color, ls="--", label=f"{g.label} (evaluation)")
            continue
        curves = []
        for r in g.runs:
            try:
                curves.append(learning_curve(r.run_dir, r.cfg))
            except MetricsError as e:
                log.warning("%s", e)
        curves = [c for c in curves if c[0].size]
        if not curves:
            continue
        xs, mean, lo, hi = _mean_curve(curves)
        ax.plot(xs, mean, color=color, label=f"{g.label} ({len(curves)} seed{'s' if len(curves) > 1 else ''})")
        if len(curves) > 1:
            ax.fill_between(xs, lo, hi, color=color, alpha=0.2, lw=0)
    ax.set_xlabel("ρ policy steps")
    ax.set_ylabel("training episode return")
    ax.set_title(f"Return vs ρ policy steps — {_table_title(t).replace('`', '')}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def _q_samples(g: Group) -> tuple[np.ndarray, list]:
    qs = [np.asarray(r.trace["q"], np.float64) for r in g.runs if r.trace]
    goals = [r.trace["goal"] for r in g.runs if r.trace]
    return (np.concatenate(qs) if qs else np.zeros((0, 1))), goals


def plot_state_visitation(t: dict, path: Path) -> Path:
    groups = [g for g in t["groups"] if any(r.trace for r in g.runs)]
    n = max(len(groups), 1)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig = _figure(4.2 * cols, 3.0 * rows)
    traces = [r.trace for g in groups for r in g.runs if r.trace]
    lo = min([min(tr["pos_low"]) for tr in traces] or [-math.pi])
    hi = max([max(tr["pos_high"]) for tr in traces] or [math.pi])
    bins = np.linspace(lo, hi, 61)
    for i, g in enumerate(groups):
        ax = fig.add_subplot(rows, cols, i + 1)
        q, goals = _q_samples(g)
        q = q.reshape(q.shape[0], -1)
        for j in range(q.shape[1]):
            ax.hist(q[:, j], bins=bins, alpha=0.8, label=f"q{j}" if q.shape[1] > 1 else None)
        for goal in sorted(set(round(x, 6) for x in goals if x is not None))[:5]:
            ax.axvline(goal, color="red", lw=1, alpha=0.7)
        ax.set_title(f"{g.label}\n{len(goals)} episode(s), {q.shape[0]} steps", fontsize=8)
        ax.set_xlabel("joint angle q (rad)", fontsize=8)
        ax.set_ylabel("visits", fontsize=8)
        ax.tick_params(labelsize=7)
        if q.shape[1] > 1:
            ax.legend(fontsize=6)
    fig.suptitle(f"State visitation (evaluation episodes) — {_table_title(t).replace('`', '')}", fontsize=10)
    return _save(fig, path)


def plot_trajectory(g: Group, run: RunEval, ref: dict, path: Path, kp_label: str) -> Path:
    tr = run.trace
    q = np.asarray(tr["q"], np.float64).reshape(len(tr["q"]), -1)
    target = np.asarray(tr["target"], np.float64).reshape(len(tr["target"]), -1)
    u = np.asarray(tr["u"], np.float64).reshape(len(tr["u"]), -1)
    r = np.asarray(tr["reward"], np.float64)
    t = np.arange(r.size)
    ret = float(r.sum())
    fig = _figure(9, 7)
    ax1, ax2, ax3 = (fig.add_subplot(3, 1, i + 1) for i in range(3))
    joint_color = (lambda j: "C0") if q.shape[1] == 1 else (lambda j: f"C{j % 10}")  # one colour a joint
    target_color = (lambda j: "C1") if q.shape[1] == 1 else joint_color
    for j in range(q.shape[1]):
        ax1.plot(t, q[:, j], color=joint_color(j), label="q (joint angle)" if j == 0 else None)
    if tr["goal"] is not None:
        ax1.axhline(tr["goal"], color="red", lw=1.5, label="goal")
    if tr["law"] in POSITION_LAWS:
        for j in range(target.shape[1]):
            ax1.step(t, target[:, j], where="post", color=target_color(j), ls="-" if q.shape[1] == 1 else "--",
                     label="a_k (position target)" + ("" if q.shape[1] == 1 else ", dashed") if j == 0 else None)
        ax1.set_ylabel("rad")
    else:
        unit = {"velocity": "velocity target (rad/s)", "int_velocity": "velocity target (rad/s)",
                "torque": "torque command"}.get(tr["law"], "target")
        axt = ax1.twinx()
        for j in range(target.shape[1]):
            axt.step(t, target[:, j], where="post", color="C1", label=f"a_k ({unit})" if j == 0 else None)
        axt.set_ylabel(f"a_k: {unit}", fontsize=8)
        ax1.set_ylabel("rad")
        extra = axt.get_legend_handles_labels()
    handles, labels = ax1.get_legend_handles_labels()
    if tr["law"] not in POSITION_LAWS:
        handles, labels = handles + extra[0], labels + extra[1]
    ax1.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.14 if tr["law"] not in
               POSITION_LAWS else 1.01, 1.0), borderaxespad=0.0)
    for j in range(u.shape[1]):
        ax2.plot(t, u[:, j], color="C2", lw=0.8, label="u_t (actuator command)" if j == 0 else None)
    ax2.set_ylabel("u_t")
    ax2.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax3.plot(t, r, color="C3", label="r_t (reward)")
    ax3.set_ylabel("r_t")
    ax3.set_xlabel(f"low-level step t ({1.0 / tr['dt']:g} Hz)")
    ax3.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    title = f"{g.label} — {ENV_LABELS.get(g.env, g.env)}{kp_label}, training seed {run.cfg.seed}: R = {_fmt(ret, 4)}"
    if ref.get("normalized"):
        score = normalized_score(ret, ref["random_return"], ref["best_baseline"]["mean_return"])
        title += f" (normalised {_fmt(score)})"
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# --- the report -----------------------------------------------------------------------------------------------------
def write_report(run_dirs: list[Path], out: Path, episodes: int | None = None, eval_seed: int | None = None,
                 per_kp: bool = False, plots: bool = True) -> Path:
    """Evaluate (or read back) every run, then write OUT/report.md, OUT/report.json and OUT/plots/*.png."""
    from evoctl.training import RunDirError

    out = Path(out)
    if episodes is not None and int(episodes) <= 0:
        raise ValueError("episodes must be positive")
    notes: list[str] = []
    seen: set[Path] = set()
    evals: list[RunEval] = []
    for d in run_dirs:
        d = Path(d)
        rp = d.resolve()
        if rp in seen:
            continue
        seen.add(rp)
        res, run_notes = evaluate_run(d, episodes, eval_seed, want_trace=plots)
        for n in run_notes:
            log.warning(n)
        notes.extend(run_notes)
        if res is not None:
            if not res.finished:
                notes.append(f"{d}: unfinished run, evaluated at {res.checkpoint} "
                             f"({res.progress.get('units_done', '?')}/{res.progress.get('units_total', '?')} units)")
            evals.append(res)
    if not evals:
        raise RunDirError("no run could be evaluated: " + ("; ".join(notes) if notes else "no run directories given"))
    return render_report(evals, out, per_kp=per_kp, plots=plots, notes=notes)


def render_report(evals: list[RunEval], out: Path, per_kp: bool = False, plots: bool = True,
                  notes: list[str] | None = None) -> Path:
    """Group evaluated runs and write the tables and plots (`write_report` without the evaluation)."""
    out = Path(out)
    notes = list(notes or [])
    groups: dict[tuple, Group] = {}
    for e in evals:
        k = group_key(e.cfg)
        groups.setdefault(k, Group(*k)).runs.append(e)
    for g in groups.values():
        g.runs.sort(key=lambda r: (int(r.cfg.seed), str(r.run_dir)))
        if len({_config_signature(r.cfg) for r in g.runs}) > 1:
            notes.append(f"{g.label} ({g.env}, K_p {kp_text(g.kp)}): its runs differ in more than the training seed "
                         f"({', '.join(str(r.run_dir) for r in g.runs)})")
        if len({(r.episodes, r.eval_seed) for r in g.runs}) > 1:
            notes.append(f"{g.label} ({g.env}): runs evaluated on different episode sets")

    tables = _tables(groups, per_kp)
    out.mkdir(parents=True, exist_ok=True)
    md = ["# EvoControl report", "",
          f"{len(evals)} run(s) in {len(groups)} group(s). Evaluation: appendix H protocol (undiscounted return of "
          f"each evaluation episode, episodes and evaluation seed as listed in `report.json`); rows as in Tables 3-5.",
          ""]
    js_tables = []
    for t in tables:
        rows = [group_row(g, t["ref"]) for g in t["groups"]]
        slug = t["env"] + (f"_{_kp_slug(t['kp'])}" if t["several_kp"] else "")
        kp_label = f", K_p = {kp_text(t['kp'])}" if t["kp"] is not None else ""
        files: dict[str, Any] = {}
        if plots:
            files["learning_curves"] = plot_learning_curves(t, out / PLOTS_DIR / f"learning_curves_{slug}.png")
            files["state_visitation"] = plot_state_visitation(t, out / PLOTS_DIR / f"state_visitation_{slug}.png")
            files["trajectories"] = {}
            for g, row in zip(t["groups"], rows):
                run = next((r for r in g.runs if r.trace), None)
                if run is None:
                    continue
                kp_part = f"_{_kp_slug(g.kp)}" if g.kp is not None else ""  # Kp-free methods: one plot for all Kp
                name = f"trajectory_{t['env']}{kp_part}_{g.slug}.png"
                if g.kp is None and t["several_kp"] and name in {p.name for p in _all_traj(js_tables)}:
                    files["trajectories"][row["label"]] = out / PLOTS_DIR / name  # drawn for an earlier Kp
                    continue
                files["trajectories"][row["label"]] = plot_trajectory(g, run, t["ref"], out / PLOTS_DIR / name,
                                                                      kp_label if g.kp is not None else "")
        md.append(_table_markdown(t, rows, per_kp))
        if plots:
            md.append(f"![learning curves]({PLOTS_DIR}/{files['learning_curves'].name}) "
                      f"![state visitation]({PLOTS_DIR}/{files['state_visitation'].name})\n")
            md.append("Trajectories: " + ", ".join(f"[{label}]({PLOTS_DIR}/{p.name})"
                                                   for label, p in files["trajectories"].items()) + "\n")
        ref = dict(t["ref"])
        if "best_baseline" in ref and isinstance(ref["best_baseline"]["kp"], tuple):
            ref["best_baseline"] = {**ref["best_baseline"], "kp": list(ref["best_baseline"]["kp"])}
        js_tables.append({
            "env": t["env"],
            "kp": list(t["kp"]) if isinstance(t["kp"], tuple) else t["kp"],
            "normalization": {**ref, "scope": "kp" if per_kp else "env"},
            "rows": rows,
            "plots": _rel(files, out),
        })
    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    _atomic_write_text(out / "report.md", "\n".join(md))
    report = {
        "format": REPORT_FORMAT,
        "normalization_scope": "kp" if per_kp else "env",
        "tables": js_tables,
        "runs": [{"run_dir": str(e.run_dir), "env": e.cfg.env, "method": e.cfg.method,
                  "variant": e.cfg.variant if e.cfg.method == "evocontrol" else None, "seed": int(e.cfg.seed),
                  "kp": e.cfg.control.kp, "checkpoint": e.checkpoint, "episodes": e.episodes,
                  "eval_seed": e.eval_seed, "mean_return": float(np.mean(e.returns)), "ci95": ci95(e.returns),
                  "finished": e.finished, "cached": e.cached} for e in evals],
        "notes": notes,
    }
    _atomic_write_text(out / "report.json", json.dumps(report, indent=1))
    return out


def _all_traj(js_tables: list[dict]):
    for t in js_tables:
        for p in t["plots"].get("trajectories", {}).values():
            yield Path(p)


def _rel(files: dict, out: Path) -> dict:
    def conv(v):
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return str(Path(v).relative_to(out))

    return conv(files)
