"""evoctl train | resume | eval | report | envs.

Bad input (unknown keys or values, wrong types, missing files, a non-empty run directory) ends with one line on
stderr naming the field and exit status 2, never a traceback. A cluster that cannot be reached or loses every
worker ends the same way with status 1; no run directory is created before the cluster answers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    pass


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (dotted, repeatable), e.g. --set ppo.num_envs=64")
    p.add_argument("--seed", type=int, default=None, help="training seed (overrides the config's)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="train these seeds together in one run, each in RUN_DIR/s<seed> (overrides the config's seeds)")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="evoctl", description="EvoControl training service (PPO + PGPE on MJX and Ray)")
    sub = ap.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a policy from a YAML config")
    t.add_argument("config", help="YAML config file (see configs/)")
    t.add_argument("--run-dir", default=None, help="where checkpoints and metrics go (default runs/<env>-<method>-<seed>)")
    _config_args(t)
    _service_args(t)

    r = sub.add_parser("resume", help="continue a run from its newest valid checkpoint")
    r.add_argument("run_dir")
    _service_args(r)

    e = sub.add_parser("eval", help="evaluate a run's policy (appendix H protocol)")
    e.add_argument("run_dir")
    e.add_argument("--episodes", type=int, default=None, help="evaluation episodes (default eval.episodes = 128)")
    e.add_argument("--json", action="store_true", help="print one JSON object on the last line of stdout")
    e.add_argument("--eval-seed", type=int, default=None, help="seed of the evaluation episodes (default eval.seed)")
    e.add_argument("--final-alpha", choices=["section", "zero"], default=None,
                   help="the controller's alpha: the last section's, or 0 (beta_NN alone); default eval.final_alpha")

    rp = sub.add_parser("report", help="tables and plots over several runs")
    rp.add_argument("run_dirs", nargs="+")
    rp.add_argument("--out", default="report", help="output folder (default ./report)")

    en = sub.add_parser("envs", help="list the environments")
    en.add_argument("--json", action="store_true")
    return ap


def _service_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", default=None, help="ES workers: a number or 'auto' (overrides service.workers)")
    p.add_argument("--address", default=None, help="join this Ray cluster (else RAY_ADDRESS, else a local Ray)")
    p.add_argument("--in-process", action="store_true", help="run without Ray (one process)")


# --- commands ---------------------------------------------------------------------------------------------------
def cmd_envs(args) -> int:
    from evoctl.envs import ENV_NAMES, build_env

    rows = [build_env(name).describe() for name in ENV_NAMES]
    if args.json:
        print(json.dumps(rows))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table("env", "obs", "action", "joints", "dt (s)", "episode steps")
        for r in rows:
            table.add_row(r["name"], str(r["observation_size"]), str(r["action_size"]), str(r["joints"]),
                          f"{r['dt']:g}", str(r["episode_steps"]))
        Console().print(table)
    return 0


def _progress_bar(total: int):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("eta"), TimeRemainingColumn(), transient=False)


def executor_for(cfg, args):
    """In-process when asked, or for the PPO-only methods (no population to farm out); else the Ray service."""
    if getattr(args, "in_process", False) or cfg.method != "evocontrol":
        from evoctl.runtime.units import units_for
        from evoctl.training.executor import InProcessExecutor

        return InProcessExecutor(units_for(cfg))
    from evoctl.config import workers_setting
    from evoctl.service.driver import RayExecutor

    workers = getattr(args, "workers", None)
    workers = None if workers is None else workers_setting(workers, "--workers")
    return RayExecutor.start(cfg, workers=workers, address=getattr(args, "address", None))


def _train_loop(cfg, args, open_run) -> int:
    """Start the executor (Ray, unless in-process) first, then `open_run() -> (run, state)`: a cluster that cannot
    be reached leaves no run directory behind."""
    executor = executor_for(cfg, args)
    try:
        run, state = open_run()
        schedule = run.ec.schedule
        total = schedule.units_total
        with _progress_bar(total) as bar:
            start = run.progress(state)["units_done"] if state is not None else 0
            task = bar.add_task("starting", total=total, completed=start)
            last = {}  # the newest figures, kept while units that don't report them run

            def progress(info):
                m = info["metrics"]
                if m.get("episodes", 0) > 0:
                    last["ret"] = m["returned_episode_return"]
                if "fitness_mean" in m:
                    last["fit"] = m["fitness_mean"]
                text = f"section {info['section'] + 1}/{schedule.sections} {info['phase']} a={info['alpha']:.3f}"
                text += "".join(f" {k}={v:.2f}" for k, v in last.items())
                bar.update(task, completed=info["units_done"], description=text)

            run.train(state, executor, progress=progress)
    finally:
        executor.close()
    where = run.dir if run.cfg.seeds is None else run.dir / f"s{run.cfg.seeds[0]}"
    print(f"done: {run.dir}  (evaluate with: evoctl eval {where})")
    return 0


def cmd_train(args) -> int:
    from evoctl.config import load_config
    from evoctl.rundir import check_new
    from evoctl.training import Run, RunGroup

    if args.seeds is not None and args.seed is not None:
        raise UsageError("--seeds: give either --seed or --seeds, not both")
    overrides = args.overrides + ([f"seeds={args.seeds}"] if args.seeds is not None else [])
    cfg = load_config(args.config, overrides, args.seed)
    seeds = f"-s{cfg.seed}" if cfg.seeds is None else "-s" + "-".join(str(s) for s in cfg.seeds)
    run_dir = args.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}" +
                                          (f"-{cfg.variant}" if cfg.method == "evocontrol" else "") + seeds)
    check_new(run_dir)  # before any cluster is started
    from evoctl.runtime.units import units_for

    units_for(cfg)  # builds the env and its controller: per-joint gains are checked before any run dir

    def create():
        run = (Run if cfg.seeds is None else RunGroup).create(run_dir, cfg)
        print(f"run directory: {run.dir}")
        return run, None

    return _train_loop(cfg, args, create)


def _open_run(run_dir, group: bool = False):
    """Open a run (with `group`, or a group of seeds) at its newest valid checkpoint, saying which bad files were
    passed over."""
    from evoctl.training import Run, open_training_run

    run, state, warnings = (open_training_run if group else Run.open)(run_dir)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    return run, state


def cmd_resume(args) -> int:
    run, state = _open_run(args.run_dir, group=True)
    if state is None:
        if run.checkpoints.list():
            raise UsageError(f"{run.dir}: no valid checkpoint to resume from (nothing was deleted)")
        print(f"{run.dir}: no checkpoint yet; starting from the beginning", file=sys.stderr)
    else:
        info = run.progress(state)
        print(f"resuming {run.dir} at section {info['section'] + 1} {info['phase']} step {info['step']}")
    return _train_loop(run.cfg, args, lambda: (run, state))


def cmd_eval(args) -> int:
    from evoctl.eval.evaluate import evaluate_returns, summary

    run, state = _open_run(args.run_dir)
    if state is None:
        raise UsageError(f"{run.dir}: no valid checkpoint to evaluate")
    episodes = args.episodes or run.cfg.eval.episodes
    if episodes <= 0:
        raise UsageError("--episodes: must be positive")
    seed = run.cfg.eval.seed if args.eval_seed is None else args.eval_seed
    returns = evaluate_returns(run.ec, state, episodes, seed, final_alpha=args.final_alpha)
    result = summary(run.ec, returns, args.final_alpha)
    result["run_dir"] = str(run.dir)
    result["progress"] = run.progress(state)
    if args.json:
        print(json.dumps(result))
    else:
        alpha = f" at alpha = {result['alpha']:g}" if run.cfg.method == "evocontrol" else ""
        print(f"{result['env']} {result['method']} {result['variant'] or ''}{alpha}: mean return "
              f"{result['mean_return']:.3f} +- {result['ci95']:.3f} (95% CI, {episodes} episodes)")
    return 0


def cmd_report(args) -> int:
    from evoctl.eval.report import write_report

    out = write_report([Path(d) for d in args.run_dirs], Path(args.out))
    print(f"report written to {out}")
    return 0


COMMANDS = {"train": cmd_train, "resume": cmd_resume, "eval": cmd_eval, "report": cmd_report, "envs": cmd_envs}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from evoctl.config import ConfigError
    from evoctl.io.checkpoint import CheckpointError
    from evoctl.rundir import RunDirError
    from evoctl.service.errors import ServiceError

    if args.command in ("train", "resume", "eval", "report"):
        from evoctl.runtime.environment import use_compilation_cache

        use_compilation_cache()
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, RunDirError, UsageError, CheckpointError) as err:
        print(f"evoctl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except ServiceError as err:
        print(f"evoctl: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("evoctl: interrupted; the newest checkpoint is intact (evoctl resume continues)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
