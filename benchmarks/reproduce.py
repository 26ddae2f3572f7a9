"""Train and evaluate the methods of the paper's Table 3 (the Brax suite and reacher1d), Table 4 (safety_reacher)
and Table 5 (reacher1d, Kp sweep), and the ablations of its appendix J.

    python benchmarks/reproduce.py --budget paper|reduced|tiny [--table 3|4|5|all|ablations|j1|j3|j8|j10 ...]
                                   [--seeds 0 1 2] [--only NAME ...] [--envs ENV ...] [--kp 0.001 1 ...]
                                   [--pop-sizes 16 32 ...] [--time-limit SECONDS] [--out benchmarks/results]
                                   [--jobs N] [--dry-run]

The ablations (`--table ablations`, or any of `j1 j3 j8 j10`), on Reacher 1D unless `--envs` names others for J.1
and J.3.1 (`--envs ant halfcheetah`): first the Table 3 cells they are scored against (`t3-ENV-random`, R's 0; the
fixed controllers and direct torque, R's 100; EvoControl (Full State) and (Target), the unablated method), then
J.1 (Table 8, `j1-ENV-ROW`: beta_NN trained by PPO), J.10 (Figures 24-25, `j10-reacher1d-rho_random-ROW`,
`...-rho_zero-ROW`: the Table 3 EvoControl runs evaluated again with rho replaced; no training), J.3.1 (Tables
10-14, `j3-1-ENV-popP-ROW`: the baselines trained for as many low-level env steps as EvoControl at es_pop_size P,
es_rollouts 1, and that EvoControl run), J.3.2 (Tables 15-19, `j3-2-reacher1d-popP-ROW`: as many sequential
steps), J.8 (Tables 26-27, `j8a-reacher1d-ROW`, `j8b-...`: rho trained by PGPE, version A "1M rho steps" and B
"the sizes of EvoControl's low-level ES"). `--pop-sizes` is J.3's sweep (default the paper's 16 32 64 128 256).

Table 3's order (the most informative cells first): EvoControl (Full State) and the six
non-EvoControl rows on every env, Ant first and Reacher 1D last; then the other five EvoControl variants. A cell's
seeds train together, in one run (`seeds`: one program, the seed a batch axis), in RUN_DIR/s<seed> each. A cell
already in one of OUT's jsonl files for this budget (any device) is skipped, so a later run (on a fresh machine too)
goes on where the last one stopped, and a cell whose run directory is there unfinished (cut off by a time limit or a
lost machine) continues from its newest checkpoint; `--dry-run` lists what would run. While a cell trains, stderr
gets its status lines, each named by the cell (at each section's end, and every EVOCTL_STATUS_EVERY seconds).
`--jobs N` trains N cells at once, a process each (`--cell`: this script for one cell), sharing the GPU and the CPU
cores that compile: a table ends sooner, and each row records `cells_at_once` beside its wall time (Table 25's
minutes are measured with `--jobs 1`, or benchmarks/paper_run.py). A cell trained over several attempts (continued
after a cut-off) keeps each attempt's device and cells at once in RUN_DIR/attempts.jsonl; its rows carry that list
(`attempts`) and the most cells it ever shared the device with.

Runs go in priority order (the most informative first: EvoControl Full State and Target + Proprio, PD Position,
Direct Torque low frequency, random), each trained in-process and evaluated with the appendix H protocol
(128 episodes, eval.seed). Every finished run is appended to OUT/reproduce-<budget>-<device>.jsonl with its
wall time and the learning curve it recorded while training (`curve`: `evoctl.io.metrics.read_curve`'s columns,
which `evoctl.eval.plots.pooled_curve` takes), so a run cut off by a time limit keeps what it finished; `evoctl report` (or --report) turns the run
directories into the tables.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import yaml

from evoctl.cli import status_every
from evoctl.config import flatten, load_config
from evoctl.eval.evaluate import evaluate_returns, summary
from evoctl.io.metrics import read_curve
from evoctl.learn.evocontrol import EvoControl
from evoctl.learn.seeds import seed_state
from evoctl.training import RunGroup
from evoctl.training.progress import reporter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_run import loop_summary  # noqa: E402


def _sizes_of(config: Path) -> list[str]:
    """A config file's settings as overrides, but its env, method, variant and seed (the cell's own)."""
    return [f"{k}={json.dumps(v)}" for k, v in flatten(yaml.safe_load(config.read_text())).items()
            if k not in ("env", "method", "variant", "seed")]


BUDGETS = {
    "paper": [],  # the config defaults are the paper's values
    # Finishes on 2 CPU cores: the same code, 200k rho steps, 4 sections, population 64 x 4 rollouts.
    "reduced": ["ppo.total_steps=204800", "ppo.num_envs=64", "ppo.num_steps=16", "ppo.num_minibatches=4",
                "es.sections=4", "es.pop_size=64", "es.rollouts=4", "es.chunk=32"],
    # Seconds a cell: this script's own tests (configs/tiny.yaml's sizes).
    "tiny": _sizes_of(Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"),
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

# --- the ablations of appendix J ----------------------------------------------------------------------------------
ABLATIONS = ["j1", "j10", "j3", "j8"]  # `--table ablations`: in this order (the cheapest informative cells first)
ABLATION_ENVS = ["reacher1d"]  # J.1 and J.3.1 take --envs (the paper's Ant and HalfCheetah too); the rest reacher1d
BASELINES = ["pd_position", "torque_lf", "pd_delta", "pd_int_velocity", "torque_hf"]  # the non-EvoControl rows
EVO_VARIANTS = ["full_state", "target_proprio", "residual_state", "target", "learned_gains", "delta_position"]
# The Table 3 cells the ablation tables score against: Random (R = 0), the baselines (R = 100 where an ablation keeps
# Table 3's baselines: J.1, J.8, J.10) and the unablated EvoControl runs J.10 evaluates again.
ABLATION_REFERENCES = ["random", "pd_position", "torque_lf", "evocontrol-full_state", "evocontrol-target",
                       "pd_delta", "pd_int_velocity", "torque_hf"]
J1_VARIANTS = ["full_state", "residual_state", "target_proprio", "target", "delta_position"]  # Table 8's rows
J3_POP_SIZES = [16, 32, 64, 128, 256]  # J.3's es_pop_size sweep (Tables 10-14 and 15-19)
J10_VARIANTS = ["full_state", "target"]  # Figures 24 and 25
J10_RHOS = ["random", "zero"]
J8_VARIANTS = ["full_state", "residual_state", "target_proprio", "target"]  # Table 27's EvoControl rows
# J.8's rho_es sizes per budget. A: "1M rho steps", K x generations x pop x 62.5 rho steps = ppo.total_steps (the
# paper: 8 x 8 x 256 x 62.5 = 1.02M; reduced: 4 x 8 x 96 x 62.5 = 192k against its 204,800). B: the sizes of
# EvoControl's low-level ES (es.pop_size, es.rollouts of the budget). PPO's env batch is unused with a PGPE-trained
# rho: kept small (configs/ablations/j8*.yaml).
J8_SIZES = {
    "paper": {"a": ["rho_es.generations=8", "rho_es.pop_size=256", "rho_es.rollouts=1"],
              "b": ["rho_es.generations=8", "rho_es.pop_size=512", "rho_es.rollouts=16"]},
    "reduced": {"a": ["rho_es.generations=8", "rho_es.pop_size=96", "rho_es.rollouts=1", "rho_es.chunk=32"],
                "b": ["rho_es.generations=8", "rho_es.pop_size=64", "rho_es.rollouts=4", "rho_es.chunk=32"]},
}
J8_COMMON = ["high_level=pgpe", "ppo.num_envs=8", "ppo.num_minibatches=1"]


def _row_overrides(row: str) -> list[str]:
    return dict(METHODS)[row] if row in dict(METHODS) else ["method=evocontrol", f"variant={row.split('-', 1)[1]}"]


def plan_ablations(tables: list[str], only: list[str] | None, envs: list[str] | None, pop_sizes: list[int] | None,
                   budget: str):
    """(cell, overrides) of the ablations in `tables` (of ABLATIONS), after the Table 3 cells they are scored
    against; J.10's cells carry no overrides: they evaluate the Table 3 EvoControl runs again (`J10_CELL`)."""
    def wanted(row):
        return not only or row in only

    jobs = []
    envs_j1 = envs or ABLATION_ENVS
    ref_envs = envs_j1 if set(tables) & {"j1", "j3"} else ABLATION_ENVS
    refs = [r for r in ABLATION_REFERENCES if wanted(r) or r == "random"]
    for env in ref_envs:
        jobs += [(f"t3-{env}-{r}", [f"env={env}", *_row_overrides(r)]) for r in refs]
    if "j1" in tables:
        for env in envs_j1:
            jobs += [(f"j1-{env}-evocontrol-{v}", [f"env={env}", "method=evocontrol", f"variant={v}", "low_level=ppo"])
                     for v in J1_VARIANTS if wanted(f"evocontrol-{v}")]
    if "j10" in tables:
        jobs += [(f"j10-reacher1d-rho_{rho}-evocontrol-{v}", []) for v in J10_VARIANTS for rho in J10_RHOS
                 if wanted(f"evocontrol-{v}")]
    if "j3" in tables:
        evo_rows = [f"evocontrol-{v}" for v in EVO_VARIANTS]
        rows = [r for r in ["evocontrol-full_state", *BASELINES, *evo_rows[1:]] if wanted(r)]
        for pop in pop_sizes or J3_POP_SIZES:
            for kind, envs_here, budget_rule, evo_extra in (
                    ("1", envs_j1, "low_level_steps", ["es.rollouts=1"]),  # J.3.1: es_rollouts 1, as the paper
                    ("2", ABLATION_ENVS, "sequential_steps", [])):  # J.3.2: the default rollouts
                for env in envs_here:
                    for r in rows:
                        extra = ([f"es.pop_size={pop}", *evo_extra] if r.startswith("evocontrol")
                                 else [f"budget={budget_rule}", f"budget_pop_size={pop}"])
                        jobs.append((f"j3-{kind}-{env}-pop{pop}-{r}", [f"env={env}", *_row_overrides(r), *extra]))
    if "j8" in tables:
        rows = [r for r in [*BASELINES, *(f"evocontrol-{v}" for v in J8_VARIANTS)] if wanted(r)]
        for version in ("a", "b"):
            jobs += [(f"j8{version}-reacher1d-{r}",
                      ["env=reacher1d", *_row_overrides(r), *J8_COMMON, *J8_SIZES[budget][version]]) for r in rows]
    return jobs


J10_CELL = re.compile(r"^j10-(?P<env>[a-z0-9_]+)-rho_(?P<rho>[a-z]+)-(?P<row>evocontrol-[a-z_]+)$")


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


def jobs_for(tables: list[str], args) -> list[tuple[str, list[str]]]:
    """Every cell of `tables` in priority order, each once (the ablations share their Table 3 cells)."""
    jobs = []
    for t in tables:
        if t in ("3", "4", "5", "all"):
            jobs += plan(t, args.only, args.kp, args.envs)
    ablations = ABLATIONS if "ablations" in tables else [t for t in ABLATIONS if t in tables]
    if ablations:
        jobs += plan_ablations(ablations, args.only, args.envs, args.pop_sizes, args.budget)
    seen = set()
    return [(c, ov) for c, ov in jobs if not (c in seen or seen.add(c))]


def evaluate_rho(cell: str, seed: int, source_dir: Path, budget: str) -> dict:
    """J.10: the trained EvoControl run in `source_dir` evaluated with rho replaced (random or zero actions)."""
    from evoctl.rundir import open_run

    rho = J10_CELL.match(cell)["rho"]
    opened = open_run(source_dir)
    if opened.state is None:
        raise SystemExit(f"{source_dir}: no valid checkpoint to evaluate for {cell}")
    ec, cfg = opened.ec, opened.cfg
    t = time.monotonic()
    returns = evaluate_returns(ec, opened.state, cfg.eval.episodes, cfg.eval.seed, final_alpha="section", rho=rho)
    row = summary(ec, returns, "section", rho)
    row.update(name=f"{cell}-s{seed}", budget=budget, device=device_name(), seeds_together=1, train_wall_s=None,
               total_wall_s=time.monotonic() - t, run_dir=str(source_dir))
    return row


def read_measured(out: Path, budget: str) -> dict[str, str | None]:
    """Cells measured before, on any device, at this budget: row name -> the run directory it trained in."""
    measured = {}
    for path in sorted(out.glob(f"reproduce-{budget}-*.jsonl")):
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                measured[rec["name"]] = rec.get("run_dir")
    return measured


ATTEMPTS = "attempts.jsonl"  # in a cell's run dir: reproduce.py's record of each attempt at training it


def record_attempt(run_dir: Path, cells_at_once: int, from_s: float | None) -> list[dict]:
    """Adds this attempt (its device, the cells training beside it, the training seconds before it) to the cell's
    run dir, which travels with the cell, and returns every attempt so far: a cell continued on another device or
    beside more cells reports its wall time as that, not as its last attempt alone."""
    append_row(run_dir / ATTEMPTS, {"device": device_name(), "cells_at_once": cells_at_once, "from_s": from_s or 0.0})
    return [json.loads(line) for line in (run_dir / ATTEMPTS).read_text().splitlines() if line.strip()]


def append_row(path: Path, row: dict) -> None:
    """One jsonl line in one write, under an exclusive lock: cells running at once (--jobs) share the file."""
    data = (json.dumps(row) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        while data:
            data = data[os.write(fd, data):]
    finally:
        os.close(fd)


def cell_command(args, cell: str) -> list[str]:
    """This script, for one cell: the same tables, envs and rows (so the cell is found), its seeds, and how many
    cells share the machine (recorded beside its wall time)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--budget", args.budget, "--table", *args.table,
           "--seeds", *map(str, args.seeds), "--out", args.out, "--cell", cell, "--cells-at-once", str(args.jobs)]
    for flag, values in (("--envs", args.envs), ("--only", args.only), ("--kp", args.kp),
                         ("--pop-sizes", args.pop_sizes)):
        if values:
            cmd += [flag, *map(str, values)]
    if args.runs_dir:
        cmd += ["--runs-dir", args.runs_dir]
    return cmd


def run_at_once(jobs, args, measured: dict, start: float) -> None:
    """The cells that still miss a seed, `args.jobs` processes at a time (one cell each). A cell's PPO fills a GPU
    far less than its ES does, and each cell compiles its own programs on the CPU cores: cells side by side finish a
    table sooner. Each row records `cells_at_once` beside its wall time. No new cell starts after --time-limit."""
    todo = [(c, ov) for c, ov in jobs if any(f"{c}-s{s}" not in measured for s in args.seeds)]
    # The GPU memory each process takes as it needs it, not the 75 % JAX preallocates by default.
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE=os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "false"))
    running: dict[subprocess.Popen, str] = {}
    failed = []
    while todo or running:
        while todo and len(running) < args.jobs:
            if args.time_limit is not None and time.monotonic() - start > args.time_limit:
                for cell, _ in todo:
                    print(f"time limit reached; not started: {cell}", flush=True)
                todo = []
                break
            cell, _ = todo.pop(0)
            print(f"start: {cell}", flush=True)
            running[subprocess.Popen(cell_command(args, cell), env=env)] = cell
        if not running:
            break
        finished = next((p for p in running if p.poll() is not None), None)
        if finished is None:
            time.sleep(0.5)
            continue
        cell = running.pop(finished)
        if finished.returncode != 0:
            failed.append(cell)
            print(f"failed ({finished.returncode}): {cell}", flush=True)
    if failed:
        raise SystemExit(f"cells that failed: {' '.join(failed)}")


class CellLines:
    """stderr, each line named by its cell. Not a terminal, so the reporter prints status lines, not a bar."""

    def __init__(self, cell: str):
        self.cell, self.at_line_start = cell, True

    def write(self, text: str) -> None:
        for part in text.splitlines(keepends=True):  # print() writes a line and its newline in two calls
            sys.stderr.write(f"{self.cell}: {part}" if self.at_line_start else part)
            self.at_line_start = part.endswith("\n")

    def flush(self) -> None:
        sys.stderr.flush()


def run_cells(jobs, args, runs_dir: Path, log_path: Path, measured: dict, start: float) -> list[Path]:
    """Each cell in turn: its missing seeds trained together and evaluated (J.10's: evaluated again), a row per seed
    appended to `log_path`. Returns the seeds' run directories."""
    done_dirs = []
    for cell, overrides in jobs:
        seeds = [seed for seed in args.seeds if f"{cell}-s{seed}" not in measured]
        for seed in sorted(set(args.seeds) - set(seeds)):
            print(f"skip (measured): {cell}-s{seed}", flush=True)
        if not seeds:
            continue
        j10 = J10_CELL.match(cell)
        if args.dry_run:
            if not j10:  # every cell's config validates before a GPU session spends time on the first
                load_config(None, BUDGETS[args.budget] + overrides + [f"seeds={seeds}"])
            what = (f"evaluate t3-{j10['env']}-{j10['row']} with rho {j10['rho']}" if j10 else " ".join(overrides))
            print(f"would run: {cell} seeds {seeds}  ({what})", flush=True)
            continue
        if args.time_limit is not None and time.monotonic() - start > args.time_limit:
            print(f"time limit reached; not started: {cell}", flush=True)
            continue
        if j10:  # no training: the Table 3 run of each seed, evaluated again
            for seed in seeds:
                source = measured.get(f"t3-{j10['env']}-{j10['row']}-s{seed}")
                if source is None or not Path(source).is_dir():
                    print(f"skip (no trained t3-{j10['env']}-{j10['row']}-s{seed} run here): {cell}-s{seed}",
                          flush=True)
                    continue
                row = evaluate_rho(cell, seed, Path(source), args.budget)
                append_row(log_path, row)
                measured[row["name"]] = source
                print(f"{cell}-s{seed}: mean return {row['mean_return']:.3f} +- {row['ci95']:.3f}", flush=True)
            continue
        run_dir = runs_dir / f"{cell}-s{'-'.join(map(str, seeds))}"
        cfg = load_config(None, BUDGETS[args.budget] + overrides + [f"seeds={seeds}"])
        t = time.monotonic()
        resumed = None
        if run_dir.exists():  # a cell cut off (a time limit, a lost machine): on from its newest checkpoint
            run, state, warnings = RunGroup.open(run_dir, cfg)
            for w in warnings:
                print(f"{cell}: {w}", flush=True)
            resumed = run.wall_before if state is not None else None
            print(f"continue: {run_dir}" + (f" (from {resumed:.0f} s of training)" if state is not None else ""),
                  flush=True)
        else:
            run, state = RunGroup.create(run_dir, cfg), None
        attempts = record_attempt(run_dir, args.cells_at_once, resumed)
        # Status lines named by the cell (plain lines, also on a terminal: --jobs runs several cells at once).
        with reporter(run.ec.schedule, run.progress(state), CellLines(cell), status_every(None)) as progress:
            state = run.train(state, progress=progress)
        # A continued cell: its earlier attempts' loop time (to their last checkpoint) plus this attempt's.
        train_s = time.monotonic() - t + (resumed or 0.0)
        loop = loop_summary(run_dir)  # the seeds' units run together: one split for the cell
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
                       train_wall_s=train_s, total_wall_s=time.monotonic() - t, run_dir=str(run_dir / f"s{seed}"),
                       loop=loop, cells_at_once=max(a["cells_at_once"] for a in attempts), resumed_after_s=resumed,
                       attempts=attempts)
            append_row(log_path, row)
            measured[row["name"]] = row["run_dir"]
            done_dirs.append(run_dir / f"s{seed}")
            print(f"{cell}-s{seed}: mean return {row['mean_return']:.3f} +- {row['ci95']:.3f}  "
                  f"({len(seeds)} seeds trained together in {train_s:.1f} s)", flush=True)
    return done_dirs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="reduced")
    ap.add_argument("--table", nargs="+", choices=["3", "4", "5", "all", "ablations", *ABLATIONS], default=["all"],
                    help="tables to run: the paper's 3, 4, 5 (all: the three), or appendix J's ablations")
    ap.add_argument("--envs", nargs="+", default=None, choices=TABLE3_ENVS,
                    help="Table 3's envs (default all); J.1's and J.3.1's (default reacher1d)")
    ap.add_argument("--dry-run", action="store_true", help="list the cells that would run, and stop")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--only", nargs="+", default=None, choices=[name for name, _ in METHODS], metavar="ROW",
                    help="these rows alone: " + " ".join(name for name, _ in METHODS))
    ap.add_argument("--kp", type=float, nargs="+", default=None, help=f"Table 5's Kp values (default {TABLE5_KP})")
    ap.add_argument("--pop-sizes", type=int, nargs="+", default=None,
                    help=f"J.3's es_pop_size sweep (default the paper's {J3_POP_SIZES})")
    ap.add_argument("--time-limit", type=float, default=None, help="stop starting new runs after this many seconds")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--runs-dir", default=None, help="where run directories go (default OUT/runs-<budget>)")
    ap.add_argument("--report", action="store_true", help="write the report when done")
    ap.add_argument("--jobs", type=int, default=1,
                    help="cells trained at once, one process each (J.10's evaluations follow them)")
    ap.add_argument("--cell", default=None, help="run this one cell of the tables (as --jobs does)")
    ap.add_argument("--cells-at-once", type=int, default=1, help=argparse.SUPPRESS)  # recorded in each row
    args = ap.parse_args(argv)
    bad = [p for p in args.pop_sizes or [] if p <= 0 or p % 2]
    if bad:
        ap.error(f"--pop-sizes: each a positive even population (antithetic pairs), got {bad[0]}")
    if args.jobs < 1:
        ap.error(f"--jobs: at least 1, got {args.jobs}")

    out = Path(args.out)
    runs_dir = Path(args.runs_dir or out / f"runs-{args.budget}")
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / f"reproduce-{args.budget}-{device_name()}.jsonl"
    jobs = jobs_for(args.table, args)
    if args.cell is not None:
        jobs = [(c, ov) for c, ov in jobs if c == args.cell]
        if not jobs:
            ap.error(f"--cell: {args.cell} is not one of the cells of --table {' '.join(args.table)}")
    start = time.monotonic()
    if args.jobs > 1 and not args.dry_run:
        trained = [(c, ov) for c, ov in jobs if not J10_CELL.match(c)]
        run_at_once(trained, args, read_measured(out, args.budget), start)
        # J.10 evaluates the Table 3 runs just trained: after them, here
        jobs = [(c, ov) for c, ov in jobs if J10_CELL.match(c)]
        measured = read_measured(out, args.budget)
        done_dirs = [Path(d) for d in (measured.get(f"{c}-s{s}") for c, _ in trained for s in args.seeds)
                     if d and Path(d).is_dir()]
    else:
        done_dirs = []
    done_dirs += run_cells(jobs, args, runs_dir, log_path, read_measured(out, args.budget), start)
    if args.report and done_dirs:
        from evoctl.eval.report import write_report

        write_report(done_dirs, out / f"report-{args.budget}-{device_name()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
