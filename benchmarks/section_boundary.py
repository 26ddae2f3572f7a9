"""EvoControl's return at section boundaries: beta_NN's initial centre and when alpha steps, at one budget.

At the reduced budget (K = 4) EvoControl (Full State) falls behind PD on Hopper, Inverted Double Pendulum,
HalfCheetah, Ant, Humanoid and Walker2d, and its learning curve falls at the section boundaries: the same beta_NN
scores far lower once alpha has stepped down (benchmarks/results/README.md). Two settings bear on it:

  es.init_center  network (flax's initialisers: a random network from the start) | zeros (EvoJAX's PGPE default)
  es.alpha_step   after_es (a section's PPO meets the new alpha first) | before_es (its PPO keeps the blend the last
                  ES evolved beta_NN at, and its ES steps alpha: line 21's beta, built before line 22 steps alpha)

and, for comparison, `--anneals none` (es.anneal: none, the J.4 ablation: alpha = 0 throughout, so no boundary
at all; alpha_step does not apply and only after_es runs) and `--obs-norms first_es` (es.obs_norm: beta_NN's
inputs standardised).

This script trains EvoControl (Full State) under each combination on each env (`--seeds`, default 0; the code path of
`reproduce.py`'s cells, one `evoctl train --in-process` process each, pinned to a core), evaluates it on the
appendix H protocol (`evoctl eval`, 128 episodes, both final alphas), and records beside it what the run's metrics
show at the boundaries: the learning curve (alpha, return) and each evolving section's mean ES fitness at its first
and last generation. Run directories that hold a finished run are evaluated again, not retrained.

    python benchmarks/section_boundary.py --envs inverted_double_pendulum ant --runs-dir DIR \\
        --out benchmarks/results/section_boundary-reduced-cpu.json [--inits ...] [--steps ...] [--jobs 2]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import queue
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_run import loop_summary  # noqa: E402
from reproduce import BUDGETS, device_name  # noqa: E402  (the budgets' overrides, as reproduce.py's cells)

from evoctl.io.metrics import read_curve, read_metrics  # noqa: E402

INITS = ("network", "zeros")
STEPS = ("after_es", "before_es")
ANNEALS = ("linear", "none")
OBS_NORMS = ("none", "first_es")


def overrides(env: str, init: str, step: str, budget: str, seed: int, anneal: str = "linear",
              obs_norm: str = "none") -> list[str]:
    return [f"env={env}", "method=evocontrol", "variant=full_state", f"seed={seed}", *BUDGETS[budget],
            f"es.init_center={init}", f"es.alpha_step={step}", f"es.anneal={anneal}", f"es.obs_norm={obs_norm}"]


def train_and_evaluate(env: str, init: str, step: str, seed: int, anneal: str, obs_norm: str, budget: str,
                       runs_dir: Path, core: int, jobs: int) -> dict:
    """One cell: trained (unless its run directory holds a finished run), then evaluated at both final alphas."""
    name = (f"{env}-{init}-{step}" + (f"-anneal_{anneal}" if anneal != "linear" else "")
            + (f"-obs_norm_{obs_norm}" if obs_norm != "none" else "") + (f"-s{seed}" if seed else ""))
    run_dir = runs_dir / name
    pin = ["taskset", "-c", str(core)] if jobs > 1 and hasattr(os, "sched_setaffinity") else []  # a core a cell
    settings = overrides(env, init, step, budget, seed, anneal, obs_norm)
    config = run_dir.with_suffix(".yaml")
    top = [o.split("=", 1) for o in settings if "." not in o.split("=", 1)[0]]  # env, method, variant, seed
    config.write_text("".join(f"{k}: {v}\n" for k, v in top))
    sets = [a for o in settings if "." in o.split("=", 1)[0] for a in ("--set", o)]
    subprocess.run([*pin, sys.executable, "-m", "evoctl", "train", str(config), *sets, "--in-process",
                    "--run-dir", str(run_dir)], check=True, stdout=subprocess.DEVNULL)
    evaluations = {}
    for final_alpha in ("section", "zero"):
        out = subprocess.run([*pin, sys.executable, "-m", "evoctl", "eval", str(run_dir), "--json", "--final-alpha",
                              final_alpha], check=True, capture_output=True, text=True).stdout
        evaluations[final_alpha] = json.loads(out.strip().splitlines()[-1])
    return {"env": env, "init_center": init, "alpha_step": step, "anneal": anneal, "obs_norm": obs_norm,
            "budget": budget, "seed": seed,
            "training_loop_s": (loop_summary(run_dir) or {}).get("loop_s"), "run_dir": str(run_dir),
            "evaluation": {a: {k: e[k] for k in ("mean_return", "ci95", "alpha")} for a, e in evaluations.items()},
            **boundaries(run_dir)}


def boundaries(run_dir: Path) -> dict:
    """What the run's metrics show at the boundaries: its learning curve, and each evolving section's mean ES
    fitness at the first and last generation."""
    curve = read_curve(run_dir)
    by_section: dict[int, list[float]] = {}
    rows = {(r["step"], r["name"]): r["value"] for r in read_metrics(run_dir, kind="es")}
    for (step, name), value in sorted(rows.items()):
        if name == "fitness_mean":
            by_section.setdefault(int(rows[(step, "section")]), []).append(value)
    alphas = {int(rows[(s, "section")]): rows[(s, "alpha")] for (s, n) in rows if n == "section"}
    return {"curve": {"alpha": curve["alpha"].tolist(), "return_mean": curve["return_mean"].round(1).tolist()},
            "es_fitness_mean": {str(k): {"alpha": alphas[k], "first": round(v[0], 1), "last": round(v[-1], 1)}
                                for k, v in sorted(by_section.items())}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", required=True)
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="reduced")
    ap.add_argument("--runs-dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True,
                    help="the result file, or a folder for section_boundary-BUDGET-DEVICE.json in it")
    ap.add_argument("--inits", nargs="+", choices=INITS, default=list(INITS))
    ap.add_argument("--steps", nargs="+", choices=STEPS, default=list(STEPS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--anneals", nargs="+", choices=ANNEALS, default=["linear"],
                    help="es.anneal: linear (EvoControl), none (J.4: alpha = 0 throughout, after_es only)")
    ap.add_argument("--obs-norms", nargs="+", choices=OBS_NORMS, default=["none"], help="es.obs_norm")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="cells at once, a core each")
    args = ap.parse_args(argv)
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    device = device_name()
    if args.out.is_dir():
        args.out = args.out / f"section_boundary-{args.budget}-{device}.json"
    cores = queue.SimpleQueue()  # a cell holds one core while it runs
    for core in range(args.jobs):
        cores.put(core)

    def cell(settings):
        core = cores.get()
        try:
            return train_and_evaluate(*settings, args.budget, args.runs_dir, core, args.jobs)
        finally:
            cores.put(core)

    cells = [(env, init, step, seed, anneal, norm)
             for env, init, step, seed, anneal, norm in itertools.product(args.envs, args.inits, args.steps, args.seeds,
                                                                          args.anneals, args.obs_norms)
             if anneal == "linear" or step == "after_es"]  # without annealing alpha never steps
    # Cells of other envs or settings already in --out stay; a cell measured again replaces its old row. The file is
    # written as each cell ends, so a run cut off keeps the cells it finished.
    cell_of = lambda r: (r["env"], r["init_center"], r["alpha_step"], r.get("anneal", "linear"),
                         r.get("obs_norm", "none"), r["budget"], r["seed"])
    rows = json.loads(args.out.read_text())["cells"] if args.out.exists() else []
    with ThreadPoolExecutor(args.jobs) as pool:
        for done in as_completed([pool.submit(cell, c) for c in cells]):
            r = done.result()
            rows = [old for old in rows if cell_of(old) != cell_of(r)] + [r]
            result = {"what": "EvoControl (Full State) under es.init_center x es.alpha_step (x es.anneal, es.obs_norm)",
                      "device": device, "machine": platform.machine(), "cells": rows}
            args.out.write_text(json.dumps(result, indent=1) + "\n")
            e = r["evaluation"]
            print(f"{r['env']:>26} {r['init_center']:>8} {r['alpha_step']:>9} {r['anneal']:>6} {r['obs_norm']:>8} "
                  f"s{r['seed']}: {e['section']['mean_return']:9.1f} +- {e['section']['ci95']:6.1f} "
                  f"(alpha {e['section']['alpha']}), alpha 0: {e['zero']['mean_return']:9.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
