"""The whole run, end to end, as a user starts it: `evoctl train CONFIG --in-process`, timed from process start to
exit, with a cold and then a warm JAX compilation cache, and the wall time split by where it went.

    python benchmarks/paper_run.py [--config configs/reacher1d.yaml] [--set es.pop_size=64 | seeds=[0,1,2] ...]
                                   [--runs cold warm] [--out benchmarks/results] [--keep-runs DIR]

Per run (from the run's metrics.parquet, whose rows carry unix timestamps, and the `wall_time` metric, which
counts from the training loop's start):
  before_loop_s     process start to the training loop: interpreter, imports, backend, model build, run directory
  first_ppo_s       the first PPO update, which includes the initial state and compiling the update
  first_es_s        the first ES generation, which includes compiling the evaluation and PGPE's tell
  ppo_median_s, es_median_s and their counts: the steady state
  after_loop_s      the last unit's row to process exit: final checkpoint, metrics, interpreter teardown
Writes OUT/paper_run-<device>.json after each run. With --log-compiles, each run's output is kept beside it
(OUT/paper_run-<device>-<cache>.log) with JAX's compile log and start-up marks, each line stamped with the seconds
since the process started: where the time before the loop and in the first units goes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import device_name, write_result  # noqa: E402

from evoctl.io.metrics import read_metrics_table  # noqa: E402


def unit_times(run_dir: Path) -> dict | None:
    """Per-unit wall times from the metrics: a unit's time is the gap between its row and the previous row. A group
    of seeds (`--set seeds=[...]`) logs each unit once per seed, at the same time: the first seed's are read."""
    seeds = sorted(run_dir.glob("s*/metrics.parquet"))
    rows = read_metrics_table(seeds[0].parent if seeds else run_dir).to_pylist()
    by_unit: dict[tuple, dict] = {}
    for r in rows:
        by_unit.setdefault((r["kind"], r["step"]), {"kind": r["kind"], "unix": r["wall_time"]})[r["name"]] = r["value"]
    units = sorted(by_unit.values(), key=lambda u: u["unix"])
    if not units:
        return None  # nothing trained (the random method) and no learning curve logged
    loop_start = units[0]["unix"] - units[0]["wall_time"]
    prev, out = loop_start, []
    for u in units:
        out.append((u["kind"], u["unix"] - prev))
        prev = u["unix"]
    return {"loop_start_unix": loop_start, "last_unix": units[-1]["unix"], "units": out}


# `python -m evoctl`, with JAX's compile log on and stamped (seconds since the interpreter started), and marks for
# the start-up steps that log nothing themselves.
_LOGGED_MAIN = """
import logging, sys, time
start = time.time()
logging.basicConfig(level=logging.WARNING, format="%(relativeCreated)9.0f ms %(threadName)s: %(message)s")
mark = lambda what: logging.warning("[start-up] %s", what)
import jax
mark("jax imported")
jax.devices()
mark("backend up: " + jax.devices()[0].device_kind)
from evoctl.cli import main
mark("evoctl imported")
sys.exit(main(sys.argv[1:]))
"""


def one_run(config: str, overrides: list[str], cache_dir: str, run_dir: Path, log: Path | None = None) -> dict:
    # The cache a user gets (evoctl's default, under XDG_CACHE_HOME), fresh or as the previous run left it.
    env = dict(os.environ, XDG_CACHE_HOME=cache_dir)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if log is not None:
        env["JAX_LOG_COMPILES"] = "1"
    entry = ["-c", _LOGGED_MAIN] if log is not None else ["-m", "evoctl"]
    cmd = [sys.executable, *entry, "train", config, "--in-process", "--run-dir", str(run_dir)]
    for o in overrides:
        cmd += ["--set", o]
    launched = time.time()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    exited = time.time()
    if log is not None:
        log.write_text(f"$ {' '.join(cmd[:1] + cmd[3:])}\n{proc.stdout}\n--- stderr ---\n{proc.stderr}")
    if proc.returncode != 0:
        raise SystemExit(f"evoctl train failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    loop = loop_summary(run_dir, launched, exited)
    if loop is None:
        raise SystemExit(f"{run_dir}: the run logged no unit (method random?): nothing to time")
    return {"total_s": exited - launched, **loop}


def loop_summary(run_dir: Path, launched: float | None = None, exited: float | None = None) -> dict | None:
    """Where a run's training loop spent its time, from its metrics (`unit_times`): the first PPO update and ES
    generation (each holding its compile), the steady medians, the totals; with the process's start and exit (unix
    seconds), the time before and after the loop too. None where the run logged no unit."""
    t = unit_times(run_dir)
    if t is None:
        return None
    kinds = lambda k: [s for kind, s in t["units"] if kind == k]
    ppo, es, sections = kinds("ppo"), kinds("es"), kinds("section")
    around = {} if launched is None else {"before_loop_s": t["loop_start_unix"] - launched,
                                          "after_loop_s": exited - t["last_unix"]}
    return {
        **around,
        "loop_s": t["last_unix"] - t["loop_start_unix"],
        "first_ppo_s": ppo[0] if ppo else None,
        "first_es_s": es[0] if es else None,
        "ppo_count": len(ppo), "ppo_median_s": statistics.median(ppo[1:]) if len(ppo) > 1 else None,
        "es_count": len(es), "es_median_s": statistics.median(es[1:]) if len(es) > 1 else None,
        "ppo_total_s": sum(ppo), "es_total_s": sum(es), "section_total_s": sum(sections),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/reacher1d.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--runs", nargs="+", default=["cold", "warm"], choices=["cold", "warm"],
                    help="cold: a fresh compilation cache; warm: the cache the previous run filled")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--keep-runs", default=None, help="put the run directories here (default: a temporary one)")
    ap.add_argument("--log-compiles", action="store_true", help="keep each run's output, with JAX's compile log")
    ap.add_argument("--name", default="paper_run", help="the result files' stem, e.g. paper_run-ant")
    args = ap.parse_args(argv)
    import jax

    result = {"device": device_name(), "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "config": args.config, "overrides": args.overrides, "runs": []}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cache = str(Path(tmp) / "jax-cache")
        runs = Path(args.keep_runs or tmp)
        for i, kind in enumerate(args.runs):
            if kind == "cold" and i > 0:
                cache = str(Path(tmp) / f"jax-cache-{i}")
            name = kind if kind not in args.runs[:i] else f"{kind}-{i}"  # a second cold run keeps the first's log
            log = Path(args.out) / f"{args.name}-{result['device']}-{name}.log" if args.log_compiles else None
            r = {"cache": kind, **one_run(args.config, args.overrides, cache, runs / f"run-{i}-{kind}", log)}
            result["runs"].append(r)
            print(f"{kind} cache: {r['total_s']:.1f} s = {r['before_loop_s']:.1f} before the loop + {r['loop_s']:.1f} "
                  f"loop + {r['after_loop_s']:.1f} after; first PPO {r['first_ppo_s']:.1f} s, first ES "
                  f"{r['first_es_s'] or 0:.1f} s; steady PPO {r['ppo_median_s'] or 0:.3f} s x {r['ppo_count']}, "
                  f"ES {r['es_median_s'] or 0:.3f} s x {r['es_count']}", flush=True)
            write_result(args.out, args.name, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
