"""evoctl train | resume | eval | report | envs | config.

Every error is one line on stderr (one per problem of a config), never a traceback, and an exit status:
- 2, bad input: unknown keys or values, wrong types, missing files, a run directory holding something else, a run
  directory another process trains (`evoctl.lock` names it), a run none of whose checkpoints reads (each file
  named with its reason);
- 1, the run failed: a cluster that cannot be reached or loses every worker (no run directory is created before
  the cluster answers), a checkpoint or metrics file that cannot be written (a full disk, a read-only volume, an
  I/O error), a diverging PPO update; the newest checkpoint on disk is intact and `evoctl resume` continues from
  it;
- 143 / 130, stopped by SIGTERM / SIGINT: the unit in flight finishes, the last completed unit is checkpointed,
  and the line says how to continue (`evoctl resume RUN_DIR`, which ends bitwise where the uninterrupted run
  would); a second signal exits at once.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

EXIT_USAGE = 2
EXIT_FAILED = 1
EVERY_S = 30.0  # seconds between two status lines where stderr is not a terminal (evoctl.training.progress)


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

    t = sub.add_parser("train", help="train a policy from a YAML config (or continue RUN_DIR's run of it)")
    t.add_argument("config", help="YAML config file (see configs/)")
    t.add_argument("--run-dir", default=None,
                   help="where checkpoints and metrics go (default runs/<env>-<method>-<seed>); a run of the same "
                        "config there is continued from its newest valid checkpoint")
    _config_args(t)
    _service_args(t)

    r = sub.add_parser("resume", help="continue a run from its newest valid checkpoint")
    r.add_argument("run_dir")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change a key that cannot change results (service.*, checkpoint.*), e.g. "
                        "--set checkpoint.keep=5")
    _service_args(r)

    c = sub.add_parser("config", help="print the resolved config: every key with its description, type and default")
    c.add_argument("config", nargs="?", default=None, help="YAML config file (default: the paper's values)")
    _config_args(c)

    e = sub.add_parser("eval", help="evaluate a run's policy (appendix H protocol)")
    e.add_argument("run_dir")
    e.add_argument("--episodes", type=int, default=None, help="evaluation episodes (default eval.episodes = 128)")
    e.add_argument("--json", action="store_true", help="print one JSON object on the last line of stdout")
    e.add_argument("--eval-seed", type=int, default=None, help="seed of the evaluation episodes (default eval.seed)")
    e.add_argument("--final-alpha", choices=["section", "zero"], default=None,
                   help="the controller's alpha: the last section's, or 0 (beta_NN alone); default eval.final_alpha")
    e.add_argument("--rho", choices=["trained", "random", "zero"], default="trained",
                   help="the high-level action at every high-level step (appendix J.10, EvoControl runs): the trained "
                        "rho's, uniformly random, or zero; the trained rho's return is printed beside it")
    e.add_argument("--html", default=None, metavar="FILE",
                   help="also write the first evaluation episode as an interactive replay (brax's HTML viewer)")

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
    p.add_argument("--status-every", type=float, default=None, metavar="SECONDS",
                   help="where stderr is not a terminal, a status line every SECONDS (default EVOCTL_STATUS_EVERY, "
                        f"else {EVERY_S:g})")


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


def cmd_config(args) -> int:
    from evoctl.config import describe

    print(describe(_load(args)), end="")
    return 0


def status_every(flag: float | None, environ=os.environ) -> float:
    """Seconds between two status lines: --status-every, else EVOCTL_STATUS_EVERY, else EVERY_S."""
    if flag is not None:
        value, name = flag, "--status-every"
    else:
        text, name = environ.get("EVOCTL_STATUS_EVERY"), "EVOCTL_STATUS_EVERY"
        try:
            value = EVERY_S if text is None else float(text)
        except ValueError:
            raise UsageError(f"{name}: expected a number of seconds, got {text!r}") from None
    if not value > 0:
        raise UsageError(f"{name}: expected a positive number of seconds, got {value:g}")
    return value


def executor_for(cfg, args):
    """In-process when asked, or for the PPO-only methods (no population to farm out); else the Ray service."""
    if getattr(args, "in_process", False) or (cfg.method != "evocontrol" and cfg.high_level == "ppo"):
        from evoctl.runtime.units import units_for
        from evoctl.training.executor import InProcessExecutor

        return InProcessExecutor(units_for(cfg))
    from evoctl.config import workers_setting
    from evoctl.service.driver import RayExecutor

    workers = getattr(args, "workers", None)
    workers = None if workers is None else workers_setting(workers, "--workers")
    return RayExecutor.start(cfg, workers=workers, address=getattr(args, "address", None))


def _train_loop(cfg, args, open_run, stop) -> int:
    """Start the executor (Ray, unless in-process) first, then `open_run() -> (run, state)`: a cluster that cannot
    be reached leaves no run directory behind. The progress goes to stderr: a bar on a terminal, else status lines.
    `stop`: the StopSignals the loop polls."""
    from evoctl.runtime.environment import runtime_line
    from evoctl.training.progress import reporter

    print(runtime_line(), flush=True)
    executor = executor_for(cfg, args)
    stop.install()  # again: Ray's ray.init sets a SIGTERM handler of its own
    try:
        run, state = open_run()
        with reporter(run.ec.schedule, run.progress(state), sys.stderr, args.status_every) as progress:
            run.train(state, executor, progress=progress, should_stop=stop)
    finally:
        executor.close()
    print(f"done: {run.dir}  (evaluate with: evoctl eval {_evaluated(run)})")
    return 0


def _training(args, body) -> int:
    """`body(stop, locks, session)` under the stop signals and the run directory's locks, which go with it however
    it ends: SIGTERM / SIGINT stop the run (`Interrupted` -> 143 / 130, one line), a second one exits at once."""
    from evoctl.rundir import RunLocks
    from evoctl.training.stop import Interrupted, StopSignals, exit_status, flush_and_exit, signal_name

    locks = RunLocks(f"evoctl {args.command}")
    session = {"dir": None}  # the run directory, once known

    def exit_now(signum):
        where = session["dir"] or "RUN_DIR"
        # One write, so a status line from the beat thread cannot split it (StatusLines writes whole lines too).
        sys.stderr.write(f"evoctl: second {signal_name(signum)}: exiting at once; the newest checkpoint on disk is "
                         f"intact (continue with: evoctl resume {where})\n")
        sys.stderr.flush()
        locks.release()
        flush_and_exit(exit_status(signum))

    with StopSignals(exit_now) as stop:
        try:
            return body(stop, locks, session)
        except Interrupted as err:
            where = session["dir"] or "RUN_DIR"
            if err.checkpoint is None and err.units_done == 0:
                done = "before its first unit"
            else:
                done = f"after unit {err.units_done}/{err.units_total}, checkpointed"
            print(f"evoctl: stopped by {signal_name(err.signum)} {done}; continue with: evoctl resume {where}",
                  file=sys.stderr, flush=True)
            return exit_status(err.signum)
        finally:
            locks.release()


def _evaluated(run) -> Path:
    """What `evoctl eval` takes for the run: its directory, or a group's first seed's."""
    return run.dir if run.cfg.seeds is None else run.dir / f"s{run.cfg.seeds[0]}"


def _load(args):
    """The config of `train` and `config`: the file, its overrides and the seed flags."""
    from evoctl.config import load_config

    if args.seeds is not None and args.seed is not None:
        raise UsageError("--seeds: give either --seed or --seeds, not both")
    overrides = args.overrides + ([f"seeds={args.seeds}"] if args.seeds is not None else [])
    return load_config(args.config, overrides, args.seed)


def cmd_train(args) -> int:
    from evoctl.rundir import check_new, is_continued_by
    from evoctl.training import Run, RunGroup
    from evoctl.training.group import seed_dir

    args.status_every = status_every(args.status_every)
    cfg = _load(args)
    seeds = f"-s{cfg.seed}" if cfg.seeds is None else "-s" + "-".join(str(s) for s in cfg.seeds)
    run_dir = args.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}" +
                                          (f"-{cfg.variant}" if cfg.method == "evocontrol" else "") + seeds)
    continuing = is_continued_by(run_dir, cfg)  # or refused: before any cluster is started
    from evoctl.runtime.units import units_for

    units_for(cfg)  # builds the env and its controller: per-joint gains are checked before any run dir
    if continuing:  # the same command run again (a job's retry, a restarted pod): the same run, continued
        return _training(args, lambda stop, locks, session: _continue(run_dir, args, cfg, "continuing", stop,
                                                                       locks, session))

    def body(stop, locks, session):
        def create():
            d = Path(run_dir)
            for lock_dir in [d] + [seed_dir(d, s) for s in cfg.seeds or ()]:
                lock_dir.mkdir(parents=True, exist_ok=True)
                locks.add(lock_dir)
            check_new(d)  # again, now that it is ours: another `train` may have filled it meanwhile
            run = (Run if cfg.seeds is None else RunGroup).create(d, cfg)
            session["dir"] = run.dir
            print(f"run directory: {run.dir}", flush=True)
            return run, None

        return _train_loop(cfg, args, create, stop)

    return _training(args, body)


def _open_run(run_dir, group: bool = False, settings=None):
    """Open a run (with `group`, or a group of seeds) at its newest valid checkpoint, saying which bad files were
    passed over; a run whose checkpoints none reads is an error naming each file and why. `settings`: the config to
    continue with (`Run.open`)."""
    from evoctl.rundir import unreadable
    from evoctl.training import Run, open_training_run

    run, state, warnings = open_training_run(run_dir, settings) if group else Run.open(run_dir)
    if state is None and run.rejected:
        raise UsageError(unreadable(run.dir, list(run.rejected)))
    if state is None and run.checkpoints.list():
        raise UsageError(f"{run.dir}: no unit that every seed of the group has a checkpoint of (nothing was deleted)")
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    return run, state


def _continue(run_dir, args, settings, verb: str, stop, locks, session) -> int:
    """Train the run (or group) in `run_dir` to its end from its newest valid checkpoint, with `settings` if given,
    holding its locks."""
    from evoctl.training.group import seed_dir

    locks.add(run_dir)  # before anything is read: the state must be the one this process goes on from
    run, state = _open_run(run_dir, group=True, settings=settings)
    for s in run.cfg.seeds or ():
        locks.add(seed_dir(run.dir, s))
    session["dir"] = run.dir
    if state is None:
        print(f"{run.dir}: no checkpoint yet; starting from the beginning", file=sys.stderr)
    else:
        info = run.progress(state)
        if info["phase"] == "done":
            print(f"{run.dir}: trained to the end already  (evaluate with: evoctl eval {_evaluated(run)})")
            return 0
        print(f"{verb} {run.dir} at section {info['section'] + 1} {info['phase']} step {info['step']}", flush=True)
    return _train_loop(run.cfg, args, lambda: (run, state), stop)


def cmd_resume(args) -> int:
    args.status_every = status_every(args.status_every)
    settings = None
    if args.overrides:
        from evoctl.config import with_settings
        from evoctl.rundir import read_config

        d = Path(args.run_dir)
        if not d.is_dir():
            raise UsageError(f"{d}: no such run directory")
        settings = with_settings(read_config(d), args.overrides)
    return _training(args, lambda stop, locks, session: _continue(args.run_dir, args, settings, "resuming", stop,
                                                                   locks, session))


def _open_evaluated(run_dir):
    """A run at its newest valid checkpoint for evaluation (`rundir.OpenedRun`), saying which bad files were passed
    over; a run with none is an error naming each file and why."""
    from evoctl.rundir import open_run, unreadable

    opened = open_run(run_dir)
    if opened.state is None:
        raise UsageError(unreadable(opened.dir, list(opened.rejected)) if opened.rejected
                         else f"{opened.dir}: no valid checkpoint to evaluate")
    for w in opened.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return opened


def cmd_eval(args) -> int:
    """Evaluate (or read back from RUN_DIR/eval.json) the run's newest checkpoint under `--rho`, beside the trained
    rho when that is another, and record what was evaluated in eval.json."""
    import numpy as np

    from evoctl.eval.cache import EvalCache, atomic_write_text
    from evoctl.eval.evaluate import RHO_LABELS, rho_refusal, summary
    from evoctl.learn.schedule import read_progress
    from evoctl.rundir import read_config

    if args.episodes is not None and args.episodes <= 0:
        raise UsageError("--episodes: must be positive")
    html = Path(args.html) if args.html is not None else None
    if html is not None and (html.is_dir() or not html.parent.is_dir()):
        raise UsageError(f"--html: {html}: " + ("a directory, not a file" if html.is_dir() else
                                                f"no such directory {html.parent}"))
    if args.rho != "trained":  # refused before the environment is built
        if not Path(args.run_dir).is_dir():
            raise UsageError(f"{args.run_dir}: no such run directory")
        refusal = rho_refusal(read_config(Path(args.run_dir)), args.rho)
        if refusal:
            raise UsageError(refusal)
    opened = _open_evaluated(args.run_dir)
    ec, state, cfg, ckpt = opened.ec, opened.state, opened.cfg, opened.checkpoint.name
    episodes = args.episodes or cfg.eval.episodes
    seed = cfg.eval.seed if args.eval_seed is None else args.eval_seed
    cache = EvalCache(opened.dir)
    entry, cached = cache.returns(ec, state, ckpt, episodes, seed, args.rho, args.final_alpha)
    result = summary(ec, np.asarray(entry["returns"], np.float64), args.final_alpha, args.rho)
    result["run_dir"] = str(opened.dir)
    result["checkpoint"] = ckpt
    result["eval_seed"] = int(seed)
    result["cached"] = cached
    result["progress"] = read_progress(ec.schedule, state)[0]
    if args.rho != "trained":
        trained, _ = cache.returns(ec, state, ckpt, episodes, seed, "trained", args.final_alpha)
        result["trained_rho"] = {"mean_return": trained["mean_return"], "ci95": trained["ci95"]}
    if html is not None:
        from evoctl.eval.replay import replay_html

        tr = cache.trace(ec, state, ckpt, seed, args.rho, args.final_alpha)
        atomic_write_text(html, replay_html(ec.bilevel.env, tr))
        result["html"] = {"path": str(html), "frames": len(tr["qpos"]), "return": float(np.sum(tr["reward"]))}
    note = cache.save()
    if note:
        print(f"warning: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(result))
        return 0
    alpha = f" at alpha = {result['alpha']:g}" if cfg.method == "evocontrol" else ""
    rho = "" if args.rho == "trained" else f", {RHO_LABELS[args.rho]}"
    line = (f"{result['env']} {result['method']} {result['variant'] or ''}{alpha}{rho}: mean return "
            f"{result['mean_return']:.3f} +- {result['ci95']:.3f} (95% CI, {episodes} episodes)")
    if args.rho != "trained":
        line += (f"; {RHO_LABELS['trained']}: {result['trained_rho']['mean_return']:.3f} +- "
                 f"{result['trained_rho']['ci95']:.3f}")
    print(line + (" (read back from eval.json)" if cached else ""))
    if html is not None:
        print(f"replay of evaluation episode 1 (return {result['html']['return']:.3f}, {result['html']['frames']} "
              f"frames): {html}")
    return 0


def cmd_report(args) -> int:
    from evoctl.eval.report import write_report

    out = write_report([Path(d) for d in args.run_dirs], Path(args.out))
    print(f"report written to {out}")
    return 0


COMMANDS = {"train": cmd_train, "resume": cmd_resume, "eval": cmd_eval, "report": cmd_report, "envs": cmd_envs,
            "config": cmd_config}


def _error(err: Exception) -> None:
    for line in str(err).splitlines() or [""]:
        print(f"evoctl: error: {line}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """The command line (`argv`, default sys.argv[1:]) to an exit status. Called without `argv`, as the process's
    entry, it may end the process itself (after the status line, with that status) rather than return."""
    args = _parser().parse_args(argv)
    from evoctl.config import ConfigError
    from evoctl.io.checkpoint import CheckpointError, WriteError
    from evoctl.rundir import RunDirError
    from evoctl.runtime.compile import background_work_running
    from evoctl.service.errors import ServiceError
    from evoctl.training.run import Diverged
    from evoctl.training.stop import flush_and_exit

    if args.command in ("train", "resume", "eval", "report"):
        from evoctl.runtime.environment import use_compilation_cache

        use_compilation_cache()
    try:
        code = COMMANDS[args.command](args)
    except (ConfigError, RunDirError, UsageError, CheckpointError) as err:
        _error(err)
        code = EXIT_USAGE
    except (ServiceError, WriteError, Diverged) as err:
        _error(err)
        code = EXIT_FAILED
    except KeyboardInterrupt:
        print("evoctl: interrupted; the newest checkpoint is intact (evoctl resume continues)", file=sys.stderr)
        code = 130
    if argv is None and background_work_running():
        # The process's own entry (argv from the command line): a compile still running in a daemon thread would
        # abort Python's shutdown, and a stopped run has no use for it. Nothing else is left to do.
        flush_and_exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
