"""`evoctl report`: the paper's tables (3-5) and figures (2, 3-12, 13-25) over a set of finished runs.

Every run is evaluated, or read back from its cache (`evoctl.eval.cache`); the runs are grouped into the rows of
Tables 3-5 with their normalised scores (`evoctl.eval.tables`), and each table gets its figures
(`evoctl.eval.plots`). Output:
  OUT/report.md      the tables as Markdown, with links to the figures and notes on the runs
  OUT/report.json    the same rows and normalisations, every run, and the figures' paths relative to OUT
  OUT/plots/*.png    file names as `evoctl.eval.plots` lists them
  OUT/replays/*.html each run's first evaluation episode in brax's HTML viewer (`evoctl.eval.replay`):
                     replay_<env>[_kp<Kp>]_<method>[_<variant>]_s<seed>.html
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from evoctl.eval.cache import RunEval, atomic_write_text, evaluate_run
from evoctl.eval.stats import ci95
from evoctl.eval.plots import table_plots
from evoctl.eval.tables import build_tables, group_row, group_runs, kp_slug, table_markdown
from evoctl.rundir import RunDirError

log = logging.getLogger(__name__)

REPORT_FORMAT = "evoctl-report/1"
PLOTS_DIR = "plots"
REPLAYS_DIR = "replays"


def write_report(run_dirs: list[Path], out: Path, episodes: int | None = None, eval_seed: int | None = None,
                 per_kp: bool = False, plots: bool = True) -> Path:
    """Evaluate (or read back) every run, then write OUT/report.md, OUT/report.json and OUT/plots/*.png."""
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
    groups, group_notes = group_runs(evals)
    notes.extend(group_notes)
    tables = build_tables(groups, per_kp)
    out.mkdir(parents=True, exist_ok=True)
    md = ["# EvoControl report", "",
          f"{len(evals)} run(s) in {len(groups)} group(s). Evaluation: appendix H protocol (undiscounted return of "
          f"each evaluation episode, episodes and evaluation seed as listed in `report.json`); rows as in Tables 3-5.",
          ""]
    js_tables = []
    drawn: set[str] = set()  # trajectory files drawn so far, shared by the Kp tables of an environment
    replayed: dict[Path, Path] = {}  # run directory -> its replay (a Kp-free run is in every Kp table)
    envs: dict[str, Any] = {}  # one environment (its model) for the replays of every run of it
    for t in tables:
        rows = [group_row(g, t["ref"]) for g in t["groups"]]
        files: dict[str, Any] = table_plots(t, out / PLOTS_DIR, drawn) if plots else {}
        md.append(table_markdown(t, rows, per_kp))
        if plots:
            md.append(f"![learning curves]({PLOTS_DIR}/{files['learning_curves'].name}) "
                      f"![state visitation]({PLOTS_DIR}/{files['state_visitation'].name})\n")
            md.append("Trajectories: " + ", ".join(f"[{label}]({PLOTS_DIR}/{p.name})"
                                                   for label, p in files["trajectories"].items()) + "\n")
            if files["rho_ablations"]:
                md.append("Without the high level's information (appendix J.10: trained, random and zero ρ): "
                          + ", ".join(f"[{label}]({PLOTS_DIR}/{p.name})" for label, p in files["rho_ablations"].items())
                          + "\n")
            files["replays"] = table_replays(t, out / REPLAYS_DIR, replayed, envs)
            if files["replays"]:
                md.append("Replays (brax's viewer, first evaluation episode): " + ", ".join(
                    f"[{label}]({REPLAYS_DIR}/{p.name})" for label, p in files["replays"].items()) + "\n")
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
    atomic_write_text(out / "report.md", "\n".join(md))
    report = {
        "format": REPORT_FORMAT,
        "normalization_scope": "kp" if per_kp else "env",
        "tables": js_tables,
        "runs": [{"run_dir": str(e.run_dir), "env": e.cfg.env, "method": e.cfg.method,
                  "variant": e.cfg.variant if e.cfg.method == "evocontrol" else None, "seed": int(e.cfg.seed),
                  "kp": e.cfg.control.kp, "checkpoint": e.checkpoint, "episodes": e.episodes,
                  "eval_seed": e.eval_seed, "mean_return": float(np.mean(e.returns)), "ci95": ci95(e.returns),
                  "finished": e.finished, "cached": e.cached,
                  "replay": str(replayed[Path(e.run_dir).resolve()].relative_to(out))
                  if Path(e.run_dir).resolve() in replayed else None} for e in evals],
        "notes": notes,
    }
    atomic_write_text(out / "report.json", json.dumps(report, indent=1))
    return out


def table_replays(t: dict, replays_dir: Path, replayed: dict[Path, Path], envs: dict) -> dict:
    """Write a replay of each run of table `t` that has a recorded episode: {"<row label>, seed <s>": path}.
    `replayed` holds the runs written for earlier tables (and gets this table's); `envs` the environments built."""
    from evoctl.envs import build_env
    from evoctl.eval.replay import replay_html

    files = {}
    for g in t["groups"]:
        for r in g.runs:
            if not r.trace or "qpos" not in r.trace:  # (a trace recorded without the replay's frames)
                continue
            key = Path(r.run_dir).resolve()
            if key not in replayed:
                stem = f"replay_{t['env']}{f'_{kp_slug(g.kp)}' if g.kp is not None else ''}_{g.slug}_s{r.cfg.seed}"
                path, n = replays_dir / f"{stem}.html", 1
                while path in replayed.values():  # two run directories of one config and seed
                    n += 1
                    path = replays_dir / f"{stem}_{n}.html"
                if r.cfg.env not in envs:
                    envs[r.cfg.env] = build_env(r.cfg.env)  # (the bodies' shapes: episode length and dt do not show)
                replays_dir.mkdir(parents=True, exist_ok=True)
                atomic_write_text(path, replay_html(envs[r.cfg.env], r.trace))
                replayed[key] = path
            files[f"{g.label}, seed {r.cfg.seed}"] = replayed[key]
    return files


def _rel(files: dict, out: Path) -> dict:
    """`files` with every path relative to OUT (report.json is read from there)."""
    def conv(v):
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return str(Path(v).relative_to(out))

    return conv(files)
