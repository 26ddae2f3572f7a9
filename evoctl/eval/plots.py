"""The report's figures, one set per table: learning curves, state visitation and one trajectory per row.

File names depend only on env / Kp / method / variant:
  learning_curves_<env>[_kp<Kp>].png     Figures 3-12: evaluation return vs rho steps (the learning curve each run
      recorded while it trained, `eval.every`), one line per group: the mean over its seeds, shaded +-1 std of the
      evaluation episodes pooled over them; runs without a recorded curve draw their training returns instead
  state_visitation_<env>[_kp<Kp>].png    histogram of q over the recorded evaluation episodes
  trajectory_<env>[_kp<Kp>]_<method>[_<variant>].png  a_k, q, goal, u_t, r_t of one episode (no Kp in the name
      for the Kp-free methods: one figure serves every Kp table)
  rho_ablation_<env>_kp<Kp>_evocontrol_<variant>.png  appendix J.10 (Figures 24-25): a_k, q with the goal, r_t
      and R of the same episode under the trained, a random and a zero rho, side by side (EvoControl rows only)
The Kp part of the first two is there only when the environment has tables for several Kp.

Figures are drawn on an Agg canvas of their own, never through pyplot, so no global backend or state is touched.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from evoctl.config import ENV_LABELS
from evoctl.eval.cache import RunEval
from evoctl.eval.stats import normalized_score
from evoctl.eval.tables import Group, fmt, kp_slug, kp_text, table_title
from evoctl.io.metrics import MetricsError, read_curve, read_metrics
from evoctl.learn.schedule import Schedule

log = logging.getLogger(__name__)

POSITION_LAWS = ("position", "delta")  # laws whose target a_k is a joint angle (plotted with q and the goal)


# --- learning curves from metrics.parquet -------------------------------------------------------------------------
def learning_curve(run_dir: Path, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(rho steps, training return) per PPO update, from the ppo rows of metrics.parquet.

    rho steps after an update = PPO updates so far * num_envs * num_steps; for evocontrol a ppo row's step
    (units done) also counts the low level's units (ES generations, or beta_NN's PPO updates) of earlier sections,
    which are subtracted. Updates in which no episode ended (their `returned_episode_return` is a placeholder 0) are
    dropped."""
    rows: dict[int, dict[str, float]] = {}
    for r in read_metrics(run_dir, kind="ppo"):
        rows.setdefault(int(r["step"]), {})[r["name"]] = r["value"]
    # the low level's units of a section: ES generations, or beta_NN's PPO updates (low_level: ppo)
    gens = Schedule.from_config(cfg, cfg.control.G, cfg.control.episode_steps).low_units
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


def mean_curve(curves: list[tuple[np.ndarray, np.ndarray]]):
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


def pooled_curve(curves: list[dict]):
    """Learning curves (`io.metrics.read_curve`'s dicts, or the same keys from a results file) of a group's seeds:
    (rho steps, mean over the seeds, std of every seed's evaluation episodes pooled) at each evaluated point, in
    training order. Points are matched by `step` (units done): two points may share a rho step (before and after an
    ES phase, which evolves beta_NN without rho steps)."""
    by_step: dict[int, list[tuple[float, float, float, float]]] = {}
    for c in curves:
        for row in zip(c["step"], c["rho_steps"], c["return_mean"], c["return_std"], c["episodes"]):
            by_step.setdefault(int(row[0]), []).append(tuple(float(v) for v in row[1:]))
    xs, means, stds = [], [], []
    for step in sorted(by_step):
        rho, m, s, n = (np.asarray(v) for v in zip(*by_step[step]))
        total = float(n.sum())
        # Law of total variance over the seeds' episodes: within-seed variance plus the spread of the seed means.
        within = float(np.sum(np.where(n > 1, s**2 * (n - 1), 0.0)))
        between = float(np.sum(n * (m - np.sum(n * m) / total) ** 2))
        xs.append(int(rho[0]))
        means.append(float(np.mean(m)))
        stds.append(math.sqrt((within + between) / (total - 1)) if total > 1 else 0.0)
    return np.asarray(xs, np.int64), np.asarray(means), np.asarray(stds)


def evaluation_curves(g: Group) -> list[dict]:
    """The learning curves the group's runs recorded (those with none, or an unreadable metrics file, left out)."""
    curves = []
    for r in g.runs:
        try:
            c = read_curve(r.run_dir)
        except MetricsError as e:
            log.warning("%s", e)
            continue
        if c["step"].size:
            curves.append(c)
    return curves


# --- drawing ------------------------------------------------------------------------------------------------------
def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    """Write the PNG under a temporary name first: a reader never finds half an image."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, format="png", bbox_inches="tight")
    os.replace(tmp, path)
    return path


def _colors(n: int):
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _seeds(n: int) -> str:
    return f"{n} seed{'s' if n > 1 else ''}"


def plot_learning_curves(t: dict, path: Path) -> Path:
    """Figures 3-12 for table `t`: the recorded evaluation curves where its runs have them (else, for the whole
    figure, the training returns of its PPO updates)."""
    fig = _figure(8, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    groups = t["groups"]
    recorded = [evaluation_curves(g) for g in groups]
    evaluated = any(recorded)
    for g, color, own in zip(groups, _colors(len(groups)), recorded):
        if g.method == "random":  # never trained: its evaluation return is the line
            _draw_level(ax, g.label, g.mean_return, color)
            continue
        if evaluated:
            if own:
                _draw_evaluation(ax, g.label, own, color)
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
        xs, mean, lo, hi = mean_curve(curves)
        ax.plot(xs, mean, color=color, label=f"{g.label} ({_seeds(len(curves))})")
        if len(curves) > 1:
            ax.fill_between(xs, lo, hi, color=color, alpha=0.2, lw=0)
    title = table_title(t).replace('`', '')
    if evaluated:
        _label_evaluation_axes(ax, title)
    else:
        _label_axes(ax, "training episode return", f"Return vs ρ policy steps — {title}")
    return _save(fig, path)


def plot_results_curves(title: str, lines: list, path: Path) -> Path:
    """Figures 3-12 from a results file's rows (`eval.results.section_curves`: each a label, its seeds' recorded
    curves, or a level for Random), drawn as the report draws them."""
    fig = _figure(8, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    for ln, color in zip(lines, _colors(len(lines))):
        if ln.level is not None:
            _draw_level(ax, ln.label, ln.level, color)
        elif ln.curves:
            _draw_evaluation(ax, ln.label, ln.curves, color)
    _label_evaluation_axes(ax, title)
    return _save(fig, path)


def _draw_level(ax, label: str, value: float, color) -> None:
    ax.axhline(value, color=color, ls="--", label=f"{label} (evaluation)")


def _draw_evaluation(ax, label: str, curves: list[dict], color) -> None:
    """A group's recorded curves: the mean over its seeds, ±1 std of their pooled evaluation episodes shaded."""
    xs, mean, std = pooled_curve(curves)
    ax.plot(xs, mean, color=color, marker=".", ms=3, label=f"{label} ({_seeds(len(curves))})")
    ax.fill_between(xs, mean - std, mean + std, color=color, alpha=0.2, lw=0)


def _label_evaluation_axes(ax, title: str) -> None:
    _label_axes(ax, "evaluation return R (mean over seeds, ±1 std shaded)",
                f"Evaluation return R vs ρ policy steps — {title}")


def _label_axes(ax, ylabel: str, title: str) -> None:
    ax.set_xlabel("ρ policy steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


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
    bins = np.linspace(lo, hi, 61)  # one bin grid for every panel, so the panels compare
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
    fig.suptitle(f"State visitation (evaluation episodes) — {table_title(t).replace('`', '')}", fontsize=10)
    return _save(fig, path)


def plot_trajectory(g: Group, run: RunEval, ref: dict, path: Path) -> Path:
    """`run`'s recorded episode; the title gives its return, normalised by `ref` where the table is."""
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
    else:  # a velocity or torque target is not an angle: it gets an axis of its own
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
    kp_label = f", K_p = {kp_text(g.kp)}" if g.kp is not None else ""
    title = f"{g.label} — {ENV_LABELS.get(g.env, g.env)}{kp_label}, training seed {run.cfg.seed}: R = {fmt(ret, 4)}"
    if ref.get("normalized"):
        score = normalized_score(ret, ref["random_return"], ref["best_baseline"]["mean_return"])
        title += f" (normalised {fmt(score)})"
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_rho_ablation(g: Group, run: RunEval, path: Path) -> Path:
    """Figures 24-25: `run`'s recorded episode under each high level (`run.trace` and `run.rho_traces`), one column
    each, the rows sharing their y-axis so the columns compare."""
    from evoctl.eval.evaluate import RHO_LABELS, RHOS

    traces = [(rho, run.trace if rho == "trained" else run.rho_traces[rho]) for rho in RHOS]
    fig = _figure(12, 6.5)
    axes = fig.subplots(3, len(traces), sharex=True, sharey="row", squeeze=False)
    G = int(run.cfg.control.G)
    for col, (rho, tr) in enumerate(traces):
        r = np.asarray(tr["reward"], np.float64)
        t = np.arange(r.size)
        q = np.asarray(tr["q"], np.float64).reshape(r.size, -1)
        a = np.asarray(tr["high_level_action"], np.float64)
        a = a.reshape(a.shape[0], -1)[: math.ceil(r.size / G)]
        ax_a, ax_q, ax_r = axes[:, col]
        for j in range(a.shape[1]):  # a_k holds for the G low-level steps of its high-level step
            ax_a.step(np.arange(a.shape[0] + 1) * G, np.append(a[:, j], a[-1, j]), where="post", lw=1,
                      color=f"C{j % 10}")
        for j in range(q.shape[1]):
            ax_q.plot(t, q[:, j], lw=1, color=f"C{j % 10}", label="q_0" if q.shape[1] == 1 else None)
        if tr["goal"] is not None:
            ax_q.axhline(tr["goal"], color="red", lw=1.5, label="q_goal")
        ax_r.plot(t, r, color="C3", lw=1)
        ax_a.set_title(f"{RHO_LABELS[rho]}\nR = {fmt(float(r.sum()), 4)}", fontsize=9)
        ax_r.set_xlabel(f"low-level step t ({1.0 / tr['dt']:g} Hz)", fontsize=8)
        for ax in (ax_a, ax_q, ax_r):
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("a_k (high-level action)", fontsize=8)
    axes[1, 0].set_ylabel("q (rad)", fontsize=8)
    axes[2, 0].set_ylabel("r_t", fontsize=8)
    if axes[1, 0].get_legend_handles_labels()[0]:
        axes[1, 0].legend(fontsize=7, loc="best")
    kp_label = f", K_p = {kp_text(g.kp)}" if g.kp is not None else ""
    fig.suptitle(f"{g.label} without the high level's information (appendix J.10) — {ENV_LABELS.get(g.env, g.env)}"
                 f"{kp_label}, training seed {run.cfg.seed}", fontsize=10)
    return _save(fig, path)


def rho_ablation_plots(t: dict, plots_dir: Path) -> dict:
    """Table `t`'s J.10 figures, {row label: path}: one per EvoControl row whose run has the ablated episodes."""
    files = {}
    for g in t["groups"]:
        run = next((r for r in g.runs if r.trace and {"random", "zero"} <= set(r.rho_traces)), None)
        if run is not None:
            path = plots_dir / f"rho_ablation_{t['env']}_{kp_slug(g.kp)}_{g.slug}.png"
            files[g.label] = plot_rho_ablation(g, run, path)
    return files


# --- one table's figures ------------------------------------------------------------------------------------------
def table_plots(t: dict, plots_dir: Path, drawn: set[str]) -> dict:
    """Draw table `t`'s figures into `plots_dir`: {"learning_curves": path, "state_visitation": path,
    "trajectories": {row label: path}}. `drawn` holds the trajectory files drawn for earlier tables (and gets this
    table's): a Kp-free group is in every Kp table of its environment and is drawn once."""
    slug = t["env"] + (f"_{kp_slug(t['kp'])}" if t["several_kp"] else "")
    files = {
        "learning_curves": plot_learning_curves(t, plots_dir / f"learning_curves_{slug}.png"),
        "state_visitation": plot_state_visitation(t, plots_dir / f"state_visitation_{slug}.png"),
        "trajectories": {},
    }
    for g in t["groups"]:
        run = next((r for r in g.runs if r.trace), None)
        if run is None:
            continue
        kp_part = f"_{kp_slug(g.kp)}" if g.kp is not None else ""
        path = plots_dir / f"trajectory_{t['env']}{kp_part}_{g.slug}.png"
        if path.name not in drawn:
            plot_trajectory(g, run, t["ref"], path)
            drawn.add(path.name)
        files["trajectories"][g.label] = path
    files["rho_ablations"] = rho_ablation_plots(t, plots_dir)
    return files
