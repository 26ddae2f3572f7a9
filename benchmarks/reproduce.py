"""Train and evaluate the methods of the paper's Table 3 (the Brax suite and reacher1d), Table 4 (safety_reacher)
and Table 5 (reacher1d, Kp sweep).

    python benchmarks/reproduce.py --budget paper|reduced [--table 3|4|5|all] [--seeds 0 1 2]
                                   [--only NAME ...] [--envs ENV ...] [--kp 0.001 1 ...] [--time-limit SECONDS]
                                   [--out benchmarks/results] [--dry-run]

Table 3's order (the most informative cells first): EvoControl (Full State) and the six
non-EvoControl rows on every env, Ant first and Reacher 1D last; then the other five EvoControl variants. A cell's
seeds train together, in one run (`seeds`: one program, the seed a batch axis), in RUN_DIR/s<seed> each. A cell already in one of OUT's jsonl files for this budget (any device) is skipped, so a later run (on a
fresh machine too) goes on where the last one stopped; `--dry-run` lists what would run.

Runs go in priority order (the most informative first: EvoControl Full State and Target + Proprio, PD Position,
Direct Torque low frequency, random), each trained in-process and evaluated with the appendix H protocol
(128 episodes, eval.seed). Every finished run is appended to OUT/reproduce-<budget>-<device>.jsonl with its
wall time and the learning curve it recorded while training (`curve`: `evoctl.io.metrics.read_curve`'s columns,
which `evoctl.eval.plots.pooled_curve` takes), so a run cut off by a time limit keeps what it finished; `evoctl report` (or --report) turns the run
directories into the tables.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from evoctl.config import load_config
from evoctl.eval.evaluate import evaluate_returns, summary
from evoctl.io.metrics import read_curve
from evoctl.learn.evocontrol import EvoControl
from evoctl.learn.seeds import seed_state
from evoctl.training import RunGroup

BUDGETS = {
    "paper": [],  # the config defaults are the paper's values
    # Finishes on 2 CPU cores: the same code, 200k rho steps, 4 sections, population 64 x 4 rollouts.
    "reduced": ["ppo.total_steps=204800", "ppo.num_envs=64", "ppo.num_steps=16", "ppo.num_minibatches=4",
                "es.sections=4", "es.pop_size=64", "es.rollouts=4", "es.chunk=32"],
}

# (name, overrides) in priority order.
METHODS = [
    ("evocontrol-full_state", ["method=evocontrol", "variant=full_state"]),
    ("evocontrol-target_proprio", ["method=evocontrol", "variant=target_proprio"]),
    ("pd_position", ["method=pd_position"]),
    ("torque_lf", ["method=torque_lf"]),
    ("random", ["method=random"]),
    ("evocontrol-delta_position", ["method=evocontrol", "variant=delta_position"]),
    ("evocontrol-learned_gains", ["method=evocontrol", "variant=learned_gains"]),
    ("evocontrol-residual_state", ["method=evocontrol", "variant=residual_state"]),
    ("evocontrol-target", ["method=evocontrol", "variant=target"]),
    ("pd_delta", ["method=pd_delta"]),
    ("pd_int_velocity", ["method=pd_int_velocity"]),
    ("torque_hf", ["method=torque_hf"]),
]
# Table 3: the envs in the order their cells are run, and its rows.
TABLE3_ENVS = ["ant", "halfcheetah", "hopper", "walker2d", "humanoid", "reacher", "pusher", "inverted_pendulum",
               "inverted_double_pendulum", "humanoidstandup", "reacher1d"]
TABLE3_FIRST = ["evocontrol-full_state", "pd_position", "pd_delta", "pd_int_velocity", "torque_hf", "torque_lf",
                "random"]
TABLE3_THEN = ["evocontrol-residual_state", "evocontrol-target_proprio", "evocontrol-target",
               "evocontrol-learned_gains", "evocontrol-delta_position"]
TABLE5_KP = [1.0, 0.001, 0.1, 10.0]
KP_FREE = {"torque_lf", "torque_hf", "random"}  # no PD term: one run serves every Kp column


def plan_table3(only: list[str] | None, envs: list[str] | None = None):
    overrides = dict(METHODS)
    jobs = []
    for rows in (TABLE3_FIRST, TABLE3_THEN):
        for env in envs or TABLE3_ENVS:
            for name in rows:
                if not only or name in only:
                    jobs.append((f"t3-{env}-{name}", [f"env={env}", *overrides[name]]))
    return jobs


def plan(table: str, only: list[str] | None, kps: list[float] | None = None, envs: list[str] | None = None):
    """(cell, overrides) in priority order; each cell trains all its seeds together (one run, `seeds`)."""
    jobs = plan_table3(only, envs) if table in ("3", "all") else []
    for name, ov in METHODS:
        if only and name not in only:
            continue
        if table in ("4", "all"):
            jobs.append((f"t4-safety_reacher-{name}", ["env=safety_reacher", *ov]))
        if table in ("5", "all"):
            # The paper's sweep varies Kp alone, keeping the Kd tuned at Kp = 1 (`kdtuned`); the earlier cells of
            # this table, named without it, derived Kd at each Kp (Kd ~ sqrt(Kp)): a labelled extra row.
            for kp in (kps or TABLE5_KP) if name not in KP_FREE else [1.0]:
                jobs.append((f"t5-reacher1d-kp{kp:g}-kdtuned-{name}",
                             ["env=reacher1d", *ov, f"control.kp={kp}", "control.kd_at_kp=1.0"]))
    return jobs


def device_name() -> str:
    d = jax.devices()[0]
    return d.device_kind.replace(" ", "_") if d.platform != "cpu" else "cpu"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="reduced")
    ap.add_argument("--table", choices=["3", "4", "5", "all"], default="all")
    ap.add_argument("--envs", nargs="+", default=None, choices=TABLE3_ENVS, help="Table 3's envs (default all)")
    ap.add_argument("--dry-run", action="store_true", help="list the cells that would run, and stop")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--kp", type=float, nargs="+", default=None, help=f"Table 5's Kp values (default {TABLE5_KP})")
    ap.add_argument("--time-limit", type=float, default=None, help="stop starting new runs after this many seconds")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--runs-dir", default=None, help="where run directories go (default OUT/runs-<budget>)")
    ap.add_argument("--report", action="store_true", help="write the report when done")
    args = ap.parse_args(argv)

    out = Path(args.out)
    runs_dir = Path(args.runs_dir or out / f"runs-{args.budget}")
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / f"reproduce-{args.budget}-{device_name()}.jsonl"
    # Cells measured before, on any device, at this budget.
    measured = {json.loads(line)["name"] for path in out.glob(f"reproduce-{args.budget}-*.jsonl")
                for line in path.read_text().splitlines() if line.strip()}
    start = time.monotonic()
    done_dirs = []
    for cell, overrides in plan(args.table, args.only, args.kp, args.envs):
        seeds = [seed for seed in args.seeds if f"{cell}-s{seed}" not in measured]
        for seed in sorted(set(args.seeds) - set(seeds)):
            print(f"skip (measured): {cell}-s{seed}", flush=True)
        if not seeds:
            continue
        if args.dry_run:
            print(f"would run: {cell} seeds {seeds}  ({' '.join(overrides)})", flush=True)
            continue
        if args.time_limit is not None and time.monotonic() - start > args.time_limit:
            print(f"time limit reached; not started: {cell}", flush=True)
            continue
        run_dir = runs_dir / f"{cell}-s{'-'.join(map(str, seeds))}"
        if run_dir.exists():
            print(f"skip (exists): {run_dir}", flush=True)
            done_dirs += [run_dir / f"s{seed}" for seed in seeds]
            continue
        cfg = load_config(None, BUDGETS[args.budget] + overrides + [f"seeds={seeds}"])
        t = time.monotonic()
        run = RunGroup.create(run_dir, cfg)
        state = run.train()
        train_s = time.monotonic() - t
        for i, seed in enumerate(seeds):
            ec = EvoControl.from_config(cfg.seed_config(seed), bilevel=run.ec.bilevel)
            one = seed_state(state, i)
            returns = evaluate_returns(ec, one, cfg.eval.episodes, cfg.eval.seed, final_alpha="section")
            row = summary(ec, returns, "section")
            if cfg.method == "evocontrol":  # Algorithm 2's last alpha <- 0 too, from the same trained state
                zero = summary(ec, evaluate_returns(ec, one, cfg.eval.episodes, cfg.eval.seed, final_alpha="zero"), "zero")
                row["alpha_zero"] = {k: zero[k] for k in ("mean_return", "ci95", "std_return", "returns")}
            # The learning curve the seed recorded while training (eval.every): Figures 3-12 without the run dirs.
            row["curve"] = {k: v.tolist() for k, v in read_curve(run_dir / f"s{seed}").items()}
            row.update(name=f"{cell}-s{seed}", budget=args.budget, device=device_name(), seeds_together=len(seeds),
                       train_wall_s=train_s, total_wall_s=time.monotonic() - t, run_dir=str(run_dir / f"s{seed}"))
            with log_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            done_dirs.append(run_dir / f"s{seed}")
            print(f"{cell}-s{seed}: mean return {row['mean_return']:.3f} +- {row['ci95']:.3f}  "
                  f"({len(seeds)} seeds trained together in {train_s:.1f} s)", flush=True)
    if args.report and done_dirs:
        from evoctl.eval.report import write_report

        write_report(done_dirs, out / f"report-{args.budget}-{device_name()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
