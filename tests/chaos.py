"""What the chaos and load tests of the Ray service share: a local cluster, the ES worker processes found through
Ray's actor table (the GCS's: no dashboard needed), and a thread that SIGKILLs a random ES worker while it is
evaluating a slice.

The kills are event-driven, not timed: a worker is killed while Ray titles its process `ray::ESWorker.evaluate` (it
is in the middle of a slice), never two within `gap_s`, and never the last one alive, so no slice comes near the
pool's limit of workers lost on one slice (`workers.MAX_ATTEMPTS`)."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import threading
import time
from pathlib import Path

import ray
from ray._private import state as ray_state
from ray.cluster_utils import Cluster

from evoctl.service.driver import RayExecutor


@contextlib.contextmanager
def local_cluster(nodes: int, cpus_per_node: int):
    """A head with no CPUs (the driver's) and `nodes` worker nodes, this process connected to it."""
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    added = [c.add_node(num_cpus=cpus_per_node) for _ in range(nodes)]
    c.wait_for_nodes()
    ray.init(address=c.address)
    try:
        yield c, added
    finally:
        ray.shutdown()
        c.shutdown()


def actor_pids(class_name: str = "ESWorker") -> dict[int, str]:
    """{pid: state} of the actors of `class_name`, of every job on this cluster (any driver's), that are alive
    (`ALIVE`: constructed) or still in their constructor (`PENDING_CREATION`)."""
    actors = ray_state.actors().values()
    return {a["Pid"]: a["State"] for a in actors if a["ActorClassName"] == class_name and a["Pid"]
            and a["State"] in ("ALIVE", "PENDING_CREATION")}


def in_method(pid: int, method: str = "ESWorker.evaluate") -> bool:
    """Whether the actor process is inside `method` now: Ray titles an actor's process `ray::CLASS.METHOD`
    while a method runs (`ray::CLASS` between calls)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0] == f"ray::{method}".encode()
    except OSError:
        return False


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


class WorkerKiller(threading.Thread):
    """SIGKILLs a random ES worker caught mid-slice (an actor caught in `method`), then waits `gap_s` before the
    next; at most `max_kills`, and never one that would leave fewer than `keep` constructed actors of its class
    alive (the pool's slices then never wait for a replacement to compile while each newcomer is killed in turn:
    kills faster than replacements compile would stop the run by design, `workers.MAX_ATTEMPTS`). `victims` holds
    the pids killed. `idle_after_s`: with none caught in `method` for that long, a constructed one is killed
    wherever it is (a slice can take milliseconds: this keeps the rate up on a fast machine). As a context manager:
    started on entry, stopped on exit."""

    def __init__(self, gap_s: float = 2.0, max_kills: int | None = None, seed: int = 0, poll_s: float = 0.002,
                 method: str = "ESWorker.evaluate", list_every_s: float = 0.25, keep: int = 1,
                 idle_after_s: float | None = None):
        super().__init__(daemon=True, name=f"{method}-killer")
        self.gap_s, self.max_kills, self.poll_s, self.method = gap_s, max_kills, poll_s, method
        self.list_every_s, self.keep, self.idle_after_s = list_every_s, keep, idle_after_s
        self.rng = random.Random(seed)
        self.victims: list[int] = []
        self.stopped = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        pids, listed, since = {}, 0.0, time.monotonic()
        try:
            while not self.stopped.is_set() and (self.max_kills is None or len(self.victims) < self.max_kills):
                if time.monotonic() - listed > self.list_every_s:  # a GCS call; the titles are cheap /proc reads
                    pids, listed = actor_pids(self.method.split(".")[0]), time.monotonic()
                    for pid in self.victims:  # the GCS may not know yet
                        pids.pop(pid, None)
                alive = sum(state == "ALIVE" for state in pids.values())
                spare = [pid for pid in pids if pids[pid] != "ALIVE" or alive - 1 >= self.keep]
                busy = [pid for pid in spare if in_method(pid, self.method)]
                if not busy and self.idle_after_s is not None and time.monotonic() - since > self.idle_after_s:
                    busy = [pid for pid in spare if pids[pid] == "ALIVE"]
                if not busy:
                    self.stopped.wait(self.poll_s)
                    continue
                pid = self.rng.choice(busy)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
                    self.victims.append(pid)
                pids.pop(pid)
                self.stopped.wait(self.gap_s)
                since = time.monotonic()
        except BaseException as err:  # noqa: BLE001 - reported by `__exit__` in the test's thread
            self.error = err

    def stop(self) -> list[int]:
        """Stop it (a kill in progress completes); the pids it killed. An error in the thread is raised here."""
        self.stopped.set()
        self.join(timeout=30)
        if self.error is not None:
            raise self.error
        return self.victims

    def finish(self, timeout_s: float = 30.0) -> list[int]:
        """Give it up to `timeout_s` to reach `max_kills`, then stop it; the pids it killed."""
        self.join(timeout=timeout_s)
        return self.stop()

    def __enter__(self) -> "WorkerKiller":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stopped.set()
        self.join(timeout=30)
        if self.error is not None and exc[0] is None:
            raise self.error


def wait_dead(pids, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    return not any(alive(p) for p in pids)


class Churning(RayExecutor):
    """The Ray executor, calling `churn(generation)` (1, 2, ...) before each generation goes to the pool: where a
    test changes the cluster or the pool between generations."""

    def __init__(self, pool, learner, churn):
        super().__init__(pool, learner)
        self.churn, self.generation = churn, 0

    def evaluate(self, state, *population):
        self.generation += 1
        self.churn(self.generation)
        return super().evaluate(state, *population)
