"""A run directory on disk, and opening one at its newest valid checkpoint (training resumes from it; evaluation
and reports read it).

RUN_DIR/
  config.yaml                 the fully resolved config (also inside every checkpoint's metadata; rewritten when the
                              run continues with other settings of the keys that cannot change results)
  checkpoints/ckpt-*.parquet  the whole training state (evoctl.io.checkpoint), newest `checkpoint.keep` + best
  metrics.parquet, tb/        per PPO update and per generation (evoctl.io.metrics)
  evoctl.lock                 while a process trains it: who (`RunLock`)
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import yaml

import evoctl
from evoctl.config import Config, ConfigError, from_stored, result_differences, result_free_text
from evoctl.io.checkpoint import CheckpointError, CheckpointManager, read_metadata, skipped_warnings
from evoctl.learn.evocontrol import EvoControl, EvoState
from evoctl.runtime.units import units_for

FORMAT = "evoctl-run/1"


def checkpoint_metadata(cfg: Config, progress: dict, runtime: dict) -> dict:
    """The `evoctl.metadata` of a run's checkpoint (docs/checkpoint-format.md §1): the format, the evoctl version
    that wrote it, the fully resolved config (every key, defaults included), the progress and the runtime."""
    return {"format": FORMAT, "evoctl": evoctl.__version__, "config": cfg.model_dump(mode="json"),
            "progress": progress, "runtime": runtime}


LOCK_FILE = "evoctl.lock"


class RunDirError(ValueError):
    """A run directory that cannot be used as asked (one line, shown to the user)."""


class RunDirLocked(RunDirError):
    """Another process trains in this run directory."""


def _lock_only(p: Path) -> bool:
    """The lock file, or a folder holding nothing else (a group's seed directory, locked before it is made)."""
    return p.name == LOCK_FILE or (p.is_dir() and all(q.name == LOCK_FILE for q in p.iterdir()))


def check_new(run_dir: str | Path) -> Path:
    """The run directory a new run may use (absent, or empty but for the locks of the process creating it), else
    RunDirError; creates nothing."""
    d = Path(run_dir)
    if d.exists() and not all(_lock_only(p) for p in d.iterdir()):
        raise RunDirError(f"{d}: run directory is not empty; use `evoctl resume {d}` or choose another --run-dir")
    return d


# --- the lock -----------------------------------------------------------------------------------------------------
def _proc_start(pid: int) -> str | None:
    """When process `pid` started (clock ticks since boot, /proc/PID/stat field 22) with this boot's id: a pid
    reused by a later process does not match. None where /proc does not tell."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None
    return f"{boot}:{stat.rsplit(')', 1)[1].split()[19]}"


def _alive(pid: int, start: str | None) -> bool:
    """Whether `pid` is a running process on this host, and (where recorded) the same one."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # someone else's process: alive
    now = _proc_start(pid)
    return start is None or now is None or now == start


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process (its lock file is unreadable)"
    return (f"{holder.get('command', 'evoctl')} (pid {holder.get('pid')} on {holder.get('host')}, "
            f"since {holder.get('started')})")


class RunLock:
    """RUN_DIR/evoctl.lock, held while one process trains the run: its host, pid and start time in the file, and an
    exclusive `flock` on it. A second process is refused with the holder named. The lock goes with the process
    (`release`, or the kernel's end of the flock). A file left by one that was killed (SIGKILL, a lost host, a pod
    rescheduled elsewhere) is taken over when its flock is free: a live holder holds it, on this host or, where the
    filesystem shares flocks between hosts (a local disk, a ReadWriteOnce volume, NFSv4), on any. On a filesystem
    without flock, only the pid tells: the file is taken over when its pid is dead on this host, and a file naming
    another host is not (only that host can tell whether it lives; the message says which file to remove)."""

    def __init__(self, path: Path, fd: int):
        self.path, self._fd = path, fd
        self._release = threading.Lock()  # a second signal releases from another thread than the main one

    @classmethod
    def acquire(cls, run_dir: str | Path, command: str = "evoctl") -> "RunLock":
        d = Path(run_dir)
        if not d.is_dir():
            raise RunDirError(f"{d}: no such run directory")
        path = d / LOCK_FILE
        for _ in range(10):  # a holder that releases while we look: look again
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise RunDirError(f"{path}: cannot create the run's lock: {os.strerror(err.errno)}") from None
            try:
                lock = cls._take(d, path, fd, command)
            except BaseException:
                os.close(fd)
                raise
            if lock is not None:
                _remove_left_temp_files(d)
                return lock
            os.close(fd)
        raise RunDirLocked(f"{d}: its lock {path} keeps changing hands; is another evoctl starting there?")

    @classmethod
    def _take(cls, d: Path, path: Path, fd: int, command: str) -> "RunLock | None":
        flocked = True
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunDirLocked(f"{d}: in use by {_describe(_read(fd))}; wait for it to end, or stop it "
                               f"(SIGTERM checkpoints and exits)") from None
        except OSError as err:
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                raise
            flocked = False  # no flock on this filesystem: the file's pid alone tells
        try:
            if os.stat(path).st_ino != os.fstat(fd).st_ino:
                return None  # released (unlinked) between our open and our flock
        except FileNotFoundError:
            return None
        holder = _read(fd)
        if holder is not None and not flocked and not cls._stale(holder):
            if holder.get("host") != socket.gethostname():
                raise RunDirLocked(f"{d}: in use by {_describe(holder)}; if that process is gone, remove {path}")
            raise RunDirLocked(f"{d}: in use by {_describe(holder)}; wait for it to end, or stop it "
                               f"(SIGTERM checkpoints and exits)")
        me = {"host": socket.gethostname(), "pid": os.getpid(), "command": command,
              "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "proc_start": _proc_start(os.getpid())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
        os.fsync(fd)
        return cls(path, fd)

    @staticmethod
    def _stale(holder: dict) -> bool:
        """A holder that is gone: its pid dead on this host, or the pid now someone else's."""
        if holder.get("host") != socket.gethostname() or not isinstance(holder.get("pid"), int):
            return False
        return holder["pid"] != os.getpid() and not _alive(holder["pid"], holder.get("proc_start"))

    def release(self) -> None:
        """Remove the lock file (if it is still this lock's) and let go. Idempotent."""
        with self._release:
            fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                os.unlink(self.path)
        except OSError:
            pass  # gone already, or a read-only volume: a dead pid's lock is taken over
        finally:
            os.close(fd)

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _remove_left_temp_files(run_dir: Path) -> None:
    """The half-written files a killed writer left (`atomic_write_table`'s `.NAME.XXXX.tmp`, `.config.yaml.tmp`):
    nothing reads them, and with the run's lock held nothing else writes them."""
    for directory in (run_dir, run_dir / "checkpoints"):
        for tmp in directory.glob(".*.tmp"):
            try:
                tmp.unlink()
            except OSError:
                pass  # a read-only volume: they stay, harmless


def _read(fd: int) -> dict | None:
    for attempt in range(2):  # a holder writing its name right now: once more, a moment later
        try:
            holder = json.loads(os.pread(fd, 4096, 0).decode())
            return holder if isinstance(holder, dict) else None
        except (OSError, ValueError):
            if attempt == 0:
                time.sleep(0.05)
    return None


class RunLocks:
    """The locks of several run directories (a group of seeds: its own and each seed's), taken in order and
    released together."""

    def __init__(self, command: str = "evoctl"):
        self.command = command
        self.held: list[RunLock] = []

    def add(self, run_dir: str | Path) -> None:
        self.held.append(RunLock.acquire(run_dir, self.command))

    def release(self) -> None:
        while True:
            try:
                lock = self.held.pop()
            except IndexError:  # all released (perhaps by another thread meanwhile)
                return
            lock.release()


def create(run_dir: str | Path, cfg: Config) -> Path:
    """A new run directory holding `cfg` as config.yaml."""
    d = check_new(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    write_config(d, cfg)
    return d


def write_config(run_dir: Path, cfg: Config) -> None:
    """`cfg` as the run's config.yaml (replaced whole: a reader never sees half of it)."""
    tmp = run_dir / ".config.yaml.tmp"
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    os.replace(tmp, run_dir / "config.yaml")


def _differences(run_dir: Path, there: Config, here: Config, keys: list[str]) -> str:
    a, b = there.model_dump(mode="json"), here.model_dump(mode="json")

    def value(data, key):
        for part in key.split("."):
            data = data[part]
        return yaml.safe_dump([data], default_flow_style=True).strip()[1:-1]

    shown = "; ".join(f"{k}: {value(a, k)} there, {value(b, k)} here" for k in keys[:3])
    more = f"; and {len(keys) - 3} more" if len(keys) > 3 else ""
    return f"{run_dir}: holds a run of another config ({shown}{more})"


def is_continued_by(run_dir: str | Path, cfg: Config) -> bool:
    """Whether `evoctl train` of `cfg` with `run_dir` continues the run there: False where a new run may start
    (`run_dir` absent or empty), True where it holds a run of the same config (keys that cannot change results,
    `config.RESULT_FREE`, aside); RunDirError where it holds anything else."""
    d = Path(run_dir)
    if not d.exists() or all(_lock_only(p) for p in d.iterdir()):
        return False
    if not (d / "config.yaml").is_file() and not CheckpointManager(d, keep=1).list():
        raise RunDirError(f"{d}: run directory is not empty and holds no evoctl run; choose another --run-dir")
    there = read_config(d)
    differ = result_differences(there, cfg)
    if differ:
        raise RunDirError(_differences(d, there, cfg, differ) + "; choose another --run-dir, or continue it as it "
                          f"was with `evoctl resume {d}`")
    return True


def continue_with(run_dir: Path, cfg: Config, settings: Config | None) -> Config:
    """The config the run of `cfg` in `run_dir` continues with: `settings` where given, which may differ from `cfg`
    only in keys that cannot change results (`config.RESULT_FREE`; RunDirError naming any other). config.yaml is
    rewritten to say so."""
    if settings is None or settings == cfg:
        return cfg
    differ = result_differences(cfg, settings)
    if differ:
        raise RunDirError(_differences(run_dir, cfg, settings, differ) + "; only "
                          + result_free_text() + " may change when a run continues")
    write_config(run_dir, settings)
    return settings


def unreadable(run_dir: Path, errors: list[CheckpointError]) -> str:
    """One line: a run directory none of whose checkpoints reads, each file named with its reason."""
    def name(path: Path | None) -> str:
        try:
            return str(Path(path).relative_to(run_dir))
        except (TypeError, ValueError):
            return str(path)

    reasons = "; ".join(f"{name(e.path)}: {e.reason}" for e in errors)
    count = f"{len(errors)} checkpoint" + ("s" if len(errors) != 1 else "")
    return f"{run_dir}: no readable checkpoint (of {count}; nothing was deleted): {reasons}"


def read_config(run_dir: Path) -> Config:
    """The config of the newest checkpoint that has a readable one, else config.yaml; either written by this or any
    earlier evoctl (`config.from_stored` migrates renamed keys)."""
    errors, invalid = [], []
    for path in reversed(CheckpointManager(run_dir, keep=1).list()):
        try:
            return from_stored(read_metadata(path)["config"])
        except CheckpointError as err:
            errors.append(err)
        except ConfigError as err:  # a key this evoctl does not know and no migration covers
            invalid.append(f"{path.relative_to(run_dir)}: its config does not validate here: "
                           + "; ".join(str(err).splitlines()))
        except Exception as err:  # noqa: BLE001 - no config in its metadata, or not a mapping
            invalid.append(f"{path.relative_to(run_dir)}: no readable config in its metadata ({type(err).__name__})")
    if not (run_dir / "config.yaml").is_file():
        if invalid:
            raise RunDirError(f"{run_dir}: " + "; ".join(invalid[:3]))
        if errors:
            raise RunDirError(unreadable(run_dir, errors))
        raise RunDirError(f"{run_dir}: not an evoctl run directory (no config.yaml, no checkpoint)")
    try:
        data = yaml.safe_load((run_dir / "config.yaml").read_text())
    except yaml.YAMLError as err:
        raise RunDirError(f"{run_dir / 'config.yaml'}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise RunDirError(f"{run_dir / 'config.yaml'}: expected a mapping of config keys")
    return from_stored(data)


@dataclass(frozen=True)
class OpenedRun:
    dir: Path
    cfg: Config
    ec: EvoControl
    state: EvoState | None  # None: no valid checkpoint yet
    warnings: list[str]  # checkpoints passed over, and why
    wall_before: float  # training wall time up to `state`
    checkpoint: Path | None  # the file `state` came from
    rejected: tuple[CheckpointError, ...] = ()  # the errors behind `warnings`, newest first


def open_run(run_dir: str | Path) -> OpenedRun:
    """A run at its newest valid checkpoint (older ones are tried in turn when the newest is damaged)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise RunDirError(f"{d}: no such run directory")
    cfg = read_config(d)
    if cfg.seeds is not None:
        seeds = ", ".join(str(d / f"s{s}") for s in cfg.seeds)
        raise RunDirError(f"{d}: a group of {len(cfg.seeds)} seeds; each is a run of its own: {seeds}")
    units = units_for(cfg)
    ec = units.ec
    manager = CheckpointManager(d, keep=1)
    loaded, rejected = manager.scan({"state": units.state_shapes()})
    warnings, rejected = skipped_warnings(rejected), tuple(rejected)
    if loaded is None:
        return OpenedRun(d, cfg, ec, None, warnings, 0.0, None, rejected)
    state = jax.tree_util.tree_map(jax.numpy.asarray, loaded.groups["state"])
    wall = float(loaded.metadata.get("progress", {}).get("wall_time", 0.0))
    return OpenedRun(d, cfg, ec, state, warnings, wall, loaded.path, rejected)
