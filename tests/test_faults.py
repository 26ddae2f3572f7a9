"""Faults a run meets on a cluster, each ending with nothing lost: SIGTERM / SIGINT (the last completed unit
checkpointed, exit 143 / 130, `resume` bitwise the uninterrupted run; a second signal exits at once), a second
process on a run directory (refused, naming the holder), a checkpoint write that fails (the run stops, the
checkpoints before it intact), a diverging PPO update (the run stops, that state never checkpointed), unreadable
checkpoints (each named with its reason). One tiny config throughout: its units compile once in this process, and
the `evoctl` subprocesses find them in the persistent compilation cache."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bits import assert_same_bits

import evoctl.io.checkpoint as ck
from evoctl.cli import main
from evoctl.config import load_config
from evoctl.io.checkpoint import CheckpointManager
from evoctl.io.metrics import read_metrics
from evoctl.rundir import LOCK_FILE, RunLock
from evoctl.runtime.units import units_for
from evoctl.training import InProcessExecutor, Run, run_to_end

ROOT = Path(__file__).resolve().parents[1]
TINY = "configs/tiny.yaml"
TOTAL = 16  # the tiny config's units


@pytest.fixture(scope="module")
def cfg():
    return load_config(TINY)


@pytest.fixture(scope="module")
def reference(cfg):
    """The uninterrupted run's final state (its compile also fills the cache the subprocesses read)."""
    return run_to_end(units_for(cfg))


@pytest.fixture(scope="module")
def finished(tmp_path_factory, reference):
    run_dir = tmp_path_factory.mktemp("runs") / "done"
    assert main(["train", TINY, "--run-dir", str(run_dir), "--in-process"]) == 0
    return run_dir


def newest(run_dir: Path):
    _, state, warnings = Run.open(run_dir)
    assert state is not None and not warnings
    return state


def counters(run_dir: Path) -> list[int]:
    m = CheckpointManager(run_dir, keep=1)
    return [m.counter_of(p) for p in m.list()]


def one_line(err: str) -> str:
    """The one line an error or a stop leaves on stderr, after the status lines a run prints there (stderr is no
    terminal here: evoctl.training.progress)."""
    lines = [line for line in err.strip().splitlines() if not line.startswith(("section ", "jax "))]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def evoctl(run_dir: Path, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "evoctl", "train", TINY, "--in-process", "--run-dir", str(run_dir),
                             "--status-every", "0.1"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env if env is not None else os.environ.copy())


# --- SIGTERM and SIGINT ---------------------------------------------------------------------------------------------
def test_sigterm_mid_run_checkpoints_exits_143_and_resumes_bitwise(tmp_path, reference):
    run_dir = tmp_path / "run"
    child = evoctl(run_dir)
    try:
        for line in child.stderr:  # a pipe, not a terminal: status lines
            if line.startswith("section 2/"):  # section 1's units are done
                child.send_signal(signal.SIGTERM)
                break
        out, err = child.communicate(timeout=300)
    finally:
        child.kill()
    assert child.returncode == 143, f"exit {child.returncode} (0: the run ended before the signal came)\n{err}"
    line = one_line(err)
    m = re.fullmatch(rf"evoctl: stopped by SIGTERM after unit (\d+)/{TOTAL}, checkpointed; "
                     rf"continue with: evoctl resume {re.escape(str(run_dir))}", line)
    assert m and 2 <= int(m.group(1)) < TOTAL, line
    assert counters(run_dir)[-1] == int(m.group(1)), "the last completed unit is the newest checkpoint"
    assert not (run_dir / LOCK_FILE).exists(), "the lock goes with the process"
    assert main(["resume", str(run_dir), "--in-process"]) == 0
    assert_same_bits(reference, newest(run_dir))


@pytest.mark.parametrize("signum, at_unit", [
    (signal.SIGTERM, 9),  # a PPO update no checkpoint follows (ppo_every = 4): the stop writes one
    (signal.SIGINT, 7),  # an ES generation
])
def test_a_signal_stops_at_the_next_unit_boundary(tmp_path, reference, monkeypatch, capsys, signum, at_unit):
    """The real handler, the signal sent to this process while the loop runs unit `at_unit`: the run stops right
    after it, that unit checkpointed, and resumes to the uninterrupted run's bits."""
    run_dir = tmp_path / "run"
    real_record, before = Run._record, signal.getsignal(signum)

    def record(self, logger, kind, info, *args):
        if info["units_done"] == at_unit and kind in ("ppo", "es"):
            os.kill(os.getpid(), signum)
        return real_record(self, logger, kind, info, *args)

    monkeypatch.setattr(Run, "_record", record)
    assert main(["train", TINY, "--run-dir", str(run_dir), "--in-process"]) == 128 + signum
    name = signal.Signals(signum).name
    assert one_line(capsys.readouterr().err) == (f"evoctl: stopped by {name} after unit {at_unit}/{TOTAL}, "
                                                 f"checkpointed; continue with: evoctl resume {run_dir}")
    assert counters(run_dir)[-1] == at_unit and not (run_dir / LOCK_FILE).exists()
    assert signal.getsignal(signum) is before, "the handlers are put back"
    monkeypatch.undo()
    assert main(["resume", str(run_dir), "--in-process"]) == 0
    assert_same_bits(reference, newest(run_dir))


def test_a_second_signal_exits_at_once(tmp_path):
    """Both signals come while the main thread waits for a cold compile (no cache: seconds of it). The second ends
    the process there, with one line, the lock released, and no abort from the compile thread."""
    run_dir = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    child = evoctl(run_dir, dict(env, EVOCTL_COMPILATION_CACHE="off"))
    try:
        for line in child.stdout:
            if line.startswith("run directory:"):
                break
        time.sleep(0.5)  # into the first unit's compile
        child.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        child.send_signal(signal.SIGTERM)
        out, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert child.returncode == 143, err
    assert one_line(err).startswith("evoctl: second SIGTERM: exiting at once;")
    assert f"evoctl resume {run_dir}" in err and not (run_dir / LOCK_FILE).exists()


# --- the run directory's lock ---------------------------------------------------------------------------------------
def test_a_second_process_on_a_run_directory_is_refused(finished, capsys):
    with RunLock.acquire(finished, "evoctl train"):  # held here, as by a live `train` (flock: one holder per open)
        assert main(["resume", str(finished), "--in-process"]) == 2
        err = one_line(capsys.readouterr().err)
        assert f"in use by evoctl train (pid {os.getpid()} on {socket.gethostname()}, since " in err, err
        assert (finished / LOCK_FILE).exists()
    assert not (finished / LOCK_FILE).exists()


def test_a_stale_lock_is_taken_over_and_another_hosts_only_where_flock_tells(finished, capsys, monkeypatch):
    dead = subprocess.Popen(["true"])
    dead.wait()
    lock = finished / LOCK_FILE
    lock.write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid, "command": "evoctl train",
                                "started": "2026-01-01T00:00:00+00:00"}))
    # ... killed while it wrote a checkpoint and the metrics: the temp files go with its lock.
    left = [finished / "checkpoints" / ".ckpt-00000016.parquet.k3x9.tmp", finished / ".metrics.parquet.a1b2.tmp"]
    for tmp in left:
        tmp.write_bytes(b"PAR1")
    assert main(["resume", str(finished), "--in-process"]) == 0  # a finished run: resumed at once
    assert not lock.exists()
    assert not any(tmp.exists() for tmp in left)
    lock.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getppid(), "command": "evoctl train",
                                "started": "2026-01-01T00:00:00+00:00", "proc_start": "another boot:1"}))
    assert main(["resume", str(finished), "--in-process"]) == 0  # a live pid, but no longer the process that locked
    assert not lock.exists()
    elsewhere = json.dumps({"host": "elsewhere", "pid": dead.pid, "command": "evoctl resume",
                            "started": "2026-01-01T00:00:00+00:00"})
    lock.write_text(elsewhere)  # a pod rescheduled onto another node: its flock went with it
    assert main(["resume", str(finished), "--in-process"]) == 0
    assert not lock.exists()
    # Where the filesystem has no flock, only the lock's host can tell whether it lives: refused, naming the file.
    lock.write_text(elsewhere)
    capsys.readouterr()

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "no locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    assert main(["resume", str(finished), "--in-process"]) == 2
    err = one_line(capsys.readouterr().err)
    assert "on elsewhere" in err and f"if that process is gone, remove {lock}" in err
    lock.unlink()


# --- checkpoint writes that fail ------------------------------------------------------------------------------------
def failing_writes(monkeypatch, how: str, code: int, nth: int = 5) -> None:
    """The `nth` checkpoint write fails with OSError(`code`): creating its temp file, writing it (after part of it),
    or renaming it onto its name. Metrics files are left alone."""
    calls = {"n": 0}

    def nth_checkpoint(directory) -> bool:
        if Path(directory).name != "checkpoints":
            return False
        calls["n"] += 1
        return calls["n"] == nth

    fail = OSError(code, os.strerror(code))
    if how == "mkstemp":
        real = ck.tempfile.mkstemp

        def mkstemp(*args, dir, **kwargs):
            if nth_checkpoint(dir):
                raise fail
            return real(*args, dir=dir, **kwargs)

        monkeypatch.setattr(ck.tempfile, "mkstemp", mkstemp)
    elif how == "write":
        real = ck.pq.write_table

        def write_table(table, where, **kwargs):
            if ck.KEY_FORMAT_VERSION in (table.schema.metadata or {}) and nth_checkpoint(Path(os.readlink(
                    f"/proc/self/fd/{where.fileno()}")).parent):
                where.write(b"PAR1" + b"\0" * 4096)  # part of a file, then the disk is full
                raise fail
            return real(table, where, **kwargs)

        monkeypatch.setattr(ck.pq, "write_table", write_table)
    else:
        real = ck.os.replace

        def replace(src, dst):
            if nth_checkpoint(Path(dst).parent):
                raise fail
            return real(src, dst)

        monkeypatch.setattr(ck.os, "replace", replace)


@pytest.mark.parametrize("how, code", [("write", errno.ENOSPC), ("mkstemp", errno.EROFS), ("replace", errno.EIO)])
def test_a_checkpoint_that_cannot_be_written_stops_the_run(tmp_path, reference, monkeypatch, capsys, how, code):
    run_dir = tmp_path / "run"
    failing_writes(monkeypatch, how, code)
    assert main(["train", TINY, "--run-dir", str(run_dir), "--in-process"]) == 1
    line = one_line(capsys.readouterr().err)
    m = re.fullmatch(rf"evoctl: error: cannot write {re.escape(str(run_dir))}/checkpoints/ckpt-(\d{{8}})\.parquet: "
                     rf"{os.strerror(code)} \({errno.errorcode[code]}\)", line)
    assert m, line
    monkeypatch.undo()
    names = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert not [n for n in names if n.startswith(".")], f"a temp file left behind: {names}"
    assert counters(run_dir)[-1] < int(m.group(1)), "nothing newer than the failed checkpoint"
    for path in CheckpointManager(run_dir, keep=1).list():
        ck.load_checkpoint(path)  # every file under a checkpoint's name is complete
    assert not (run_dir / LOCK_FILE).exists()
    assert main(["resume", str(run_dir), "--in-process"]) == 0
    assert_same_bits(reference, newest(run_dir))


# --- divergence -----------------------------------------------------------------------------------------------------
def poisoned(state):
    """`state` with one NaN in rho's first layer, as a diverging update would leave it."""
    kernel = state.ppo.params["params"]["Dense_0"]["kernel"]
    params = jax.tree_util.tree_map(lambda x: x, state.ppo.params)
    params["params"]["Dense_0"]["kernel"] = kernel.at[(0,) * kernel.ndim].set(jnp.nan)
    return state.replace(ppo=state.ppo.replace(params=params))


class PoisonedUpdate(InProcessExecutor):
    """The `at`-th PPO update goes non-finite."""

    def __init__(self, units, at: int):
        super().__init__(units)
        self.at, self.updates = at, 0

    def ppo_update(self, state):
        self.updates += 1
        return super().ppo_update(poisoned(state) if self.updates == self.at else state)


def test_the_ppo_update_flags_a_non_finite_loss_gradient_or_parameter(cfg):
    units = units_for(cfg)
    state = units.init()
    _, metrics = units.ppo_update(state)
    assert bool(metrics["finite"])
    _, metrics = units.ppo_update(poisoned(state))
    assert not bool(metrics["finite"])


def test_a_diverging_run_stops_naming_the_unit_and_keeps_the_last_finite_checkpoint(tmp_path, cfg, reference,
                                                                                   monkeypatch, capsys):
    run_dir = tmp_path / "run"
    monkeypatch.setattr("evoctl.cli.executor_for", lambda cfg, args: PoisonedUpdate(units_for(cfg), at=5))
    assert main(["train", TINY, "--run-dir", str(run_dir), "--in-process"]) == 1
    line = one_line(capsys.readouterr().err)
    # The 5th PPO update is unit 9: section 3's first (sections 1 and 2 have two each, and no generation in 1).
    assert line == (f"evoctl: error: {run_dir}: training diverged: non-finite PPO loss, gradient or parameters in "
                    f"the update at section 3/4 ppo step 0 (unit 9/{TOTAL}); it is not checkpointed: the newest "
                    f"checkpoint (ckpt-00000008.parquet) is the last finite state"), line
    assert counters(run_dir)[-1] == 8
    for path in CheckpointManager(run_dir, keep=1).list():
        groups, _ = ck.load_checkpoint(path)
        ppo = {k: a for k, a in groups["state"].items() if re.match(r"ppo/(params|opt_state|obs_norm|rew_norm)/", k)}
        assert ppo and all(np.isfinite(a).all() for a in ppo.values() if a.dtype.kind == "f"), path
    rows = read_metrics(run_dir, "ppo", "loss")
    assert rows and max(r["step"] for r in rows) < 9, "the diverged update is not logged"
    monkeypatch.undo()
    assert main(["resume", str(run_dir), "--in-process"]) == 0  # from the last finite checkpoint
    assert_same_bits(reference, newest(run_dir))


def test_es_members_with_non_finite_returns_rank_worst_and_are_counted(tmp_path, cfg):
    class NonFiniteMembers(InProcessExecutor):
        generations = 0

        def evaluate(self, state):
            fitness = super().evaluate(state)
            self.generations += 1
            if self.generations == 2:  # 3 of 8 members: nan, +inf (would rank best), -inf
                fitness = fitness.at[:3].set(jnp.array([jnp.nan, jnp.inf, -jnp.inf]))
            return fitness

    run = Run.create(tmp_path / "run", cfg)
    final = run.train(executor=NonFiniteMembers(run.units))
    counted = {r["step"]: r["value"] for r in read_metrics(run.dir, "es", "num_nonfinite")}
    assert counted == {7: 0.0, 8: 3.0, 11: 0.0, 12: 0.0, 15: 0.0, 16: 0.0}, counted
    best = {r["step"]: r["value"] for r in read_metrics(run.dir, "es", "gen_best_index")}
    assert best[8] >= 3, "a non-finite member is never the generation's best"
    assert bool(jnp.isfinite(final.pgpe.center).all() & jnp.isfinite(final.pgpe.std).all())
    assert bool(jnp.isfinite(final.beta_flat).all() & jnp.isfinite(final.pgpe.best_fitness))


# --- unreadable checkpoints -----------------------------------------------------------------------------------------
def unreadable_checkpoints(good: Path, into: Path) -> dict[str, str]:
    """Five checkpoints none of which reads, from the good file `good`: {name: the reason's words}."""
    into.mkdir(parents=True)
    data = good.read_bytes()
    (into / "ckpt-00000001.parquet").write_bytes(b"")
    (into / "ckpt-00000002.parquet").write_bytes(data[: len(data) // 2])
    (into / "ckpt-00000003.parquet").write_bytes(np.random.default_rng(0).bytes(2048))
    table = pq.read_table(good)
    cells = table.column("data").to_pylist()
    cells[0] = bytes([cells[0][0] ^ 1]) + cells[0][1:]
    cells = pa.array(cells, table.schema.field("data").type)
    bad_crc = table.set_column(table.column_names.index("data"), "data", cells)
    pq.write_table(bad_crc, into / "ckpt-00000004.parquet")
    meta = dict(table.schema.metadata)
    meta[ck.KEY_FORMAT_VERSION] = b"2"
    pq.write_table(table.replace_schema_metadata(meta), into / "ckpt-00000005.parquet")
    return {"ckpt-00000001.parquet": "empty", "ckpt-00000002.parquet": "truncated",
            "ckpt-00000003.parquet": "not a Parquet file", "ckpt-00000004.parquet": "bad CRC",
            "ckpt-00000005.parquet": "newer format"}


def test_unreadable_checkpoints_are_each_named_with_the_reason(tmp_path, finished, capsys):
    good = CheckpointManager(finished, keep=1).list()[-1]
    run_dir = tmp_path / "run"
    reasons = unreadable_checkpoints(good, run_dir / "checkpoints")
    loaded, errors = CheckpointManager(run_dir, keep=1).scan()
    assert loaded is None and [e.path.name for e in errors] == sorted(reasons, reverse=True)
    for e in errors:
        assert reasons[e.path.name] in e.reason and "\n" not in e.reason, e.reason
    for command in (["resume", str(run_dir), "--in-process"], ["eval", str(run_dir)]):
        assert main(command) == 2  # no config.yaml either: the files are all there is
        line = one_line(capsys.readouterr().err)
        assert line.startswith(f"evoctl: error: {run_dir}: no readable checkpoint (of 5 checkpoints; nothing was "
                               f"deleted): "), line
        for name, reason in reasons.items():
            assert re.search(rf"checkpoints/{name}: [^;]*{reason}", line), (name, line)
    (run_dir / "config.yaml").write_text((finished / "config.yaml").read_text())
    assert main(["resume", str(run_dir), "--in-process"]) == 2
    line = one_line(capsys.readouterr().err)
    assert all(f"checkpoints/{name}: " in line for name in reasons), line
    assert len(list((run_dir / "checkpoints").iterdir())) == 5, "nothing was deleted"
