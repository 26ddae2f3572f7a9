"""ES workers (actors that evaluate slices of a generation's population) and the pool that farms them out.

Per generation the pool puts the generation's inputs (`Units.es_inputs`) in the object store once and hands every worker that
same ref and the slice [start, start + count) it is to evaluate; a worker sends back only that slice's fitness.
A member's fitness is a pure function of those inputs and its index (members go through in fixed-size chunks), so
a slice can be rerun on any worker with the same bits. That is all the fault handling needs: a worker that dies or
hangs past `service.worker_timeout_s` is dropped, its slice goes to a live worker, and a replacement is started.
A worker compiles in its constructor and joins once that is done, so a newcomer never stalls a generation.
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import numpy as np
import ray

from evoctl.runtime.environment import actor_env
from evoctl.runtime.units import BETA, population_size, populations, units_for
from evoctl.service.errors import ServiceError

SMALL_CLUSTER_CPUS = 4  # at most this many CPUs in all: leave one to the driver and the learner
WORKER_GPUS = 0.75  # no two workers fit on one GPU, and the learner's share (1 - this) fits beside one
LOST = (
    ray.exceptions.RayActorError,  # died, was killed, its node was lost, or is unreachable
    ray.exceptions.WorkerCrashedError,
    ray.exceptions.ObjectLostError,
    ray.exceptions.ActorUnschedulableError,
    ray.exceptions.OutOfMemoryError,
)
MAX_ATTEMPTS = 4  # a slice that kills this many workers is not bad luck: stop rather than kill them all


class NoWorkersError(ServiceError):
    pass


# --- sizing (pure) ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WorkerPlan:
    count: int
    num_cpus: float = 1.0
    num_gpus: float = 0.0


def plan_workers(setting, nodes: list[dict]) -> WorkerPlan:
    """How many ES workers, and what each asks for, given the alive nodes' resources (`ray.nodes()[i]["Resources"]`).

    `auto`: one per GPU if there are GPUs, else one per CPU, less one for the driver and learner on small clusters;
    a number (validated by the config: evoctl.config.workers_setting) is taken as it is.
    """
    gpus = sum(int(n.get("GPU", 0)) for n in nodes)
    cpus = sum(int(n.get("CPU", 0)) for n in nodes)
    per_gpu = WORKER_GPUS if gpus else 0.0
    if setting != "auto":
        return WorkerPlan(setting, 1.0, per_gpu)
    if gpus:
        return WorkerPlan(gpus, 1.0, per_gpu)
    spare = 1 if cpus <= SMALL_CLUSTER_CPUS else 0
    return WorkerPlan(max(1, cpus - spare))


def plan_slices(pop_size: int, chunk: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous (start, count) slices for `workers` workers, in whole chunks. A worker pays for a whole chunk
    however few of its members are real, so splitting finer would not be faster: with fewer chunks than workers,
    some workers get nothing. Earlier slices take the extra chunks, so the partial last chunk sits in a short one."""
    chunk = min(chunk, pop_size)
    chunks = -(-pop_size // chunk)
    n = max(1, min(workers, chunks))
    per, extra = divmod(chunks, n)
    out, start = [], 0
    for i in range(n):
        stop = min(pop_size, start + (per + (i < extra)) * chunk)
        out.append((start, stop - start))
        start = stop
    return out


def worker_options(plan: WorkerPlan, env: dict[str, str]) -> dict:
    """An ES worker's Ray options: its plan's share of a CPU and a GPU, spread over the nodes."""
    return {"num_cpus": plan.num_cpus, "num_gpus": plan.num_gpus, "scheduling_strategy": "SPREAD",
            "runtime_env": {"env_vars": env}}


def alive_nodes() -> list[dict]:
    return [n["Resources"] for n in ray.nodes() if n["Alive"]]


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:200]}"


# --- the actor --------------------------------------------------------------------------------------------------
@ray.remote(max_restarts=0)  # the pool replaces dead workers itself: a fresh actor, a fresh readiness signal
class ESWorker:
    def __init__(self, cfg):
        self.started_unix = time.time()
        self.units = units_for(cfg)
        # Compile now with inputs of the right shapes (the values do not matter): a worker that answers `info` is
        # ready to evaluate at full speed.
        zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), self.units.state_shapes())
        for population in populations(cfg):
            inputs = self.units.es_inputs(zeros, population)
            self.units.slice_fitness(inputs, 0, self.units.chunk_size(population), population)
        self.ready_unix = time.time()

    def info(self) -> dict:
        return {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id(),
                "started_unix": self.started_unix, "ready_unix": self.ready_unix}

    def evaluate(self, inputs: dict, start: int, count: int, population: str = BETA) -> np.ndarray:
        return self.units.slice_fitness(inputs, start, count, population)


# --- the pool ---------------------------------------------------------------------------------------------------
@dataclass(eq=False)
class _Worker:
    actor: ray.actor.ActorHandle
    ready: ray.ObjectRef  # resolves to `info` once the constructor (and its compile) is done
    info: dict | None = None


class _Slice(NamedTuple):
    start: int
    count: int
    attempts: int = 0  # workers lost while evaluating it


class ESWorkerPool:
    """`evaluate(inputs) -> fitness (pop_size,)` over Ray actors, spread over the cluster's nodes.

    `workers`: a number or 'auto' (default: `service.workers`); with 'auto' the target follows the cluster's
    resources, re-read every generation, so a node that joins is used as soon as its workers have compiled.
    `num_gpus` overrides what each worker asks for.
    """

    def __init__(self, cfg, workers=None, num_gpus: float | None = None):
        self.cfg = cfg
        self.setting = cfg.service.workers if workers is None else workers
        self.worker_timeout_s = cfg.service.worker_timeout_s
        self.no_worker_timeout_s = cfg.service.no_worker_timeout_s
        self.plan = plan_workers(self.setting, alive_nodes())
        if num_gpus is not None:
            self.plan = replace(self.plan, num_gpus=num_gpus)
        self.env = actor_env(gpu=self.plan.num_gpus > 0)
        # GPU workers start one at a time until one is ready: the others then load its executable from the shared
        # compilation cache. Compiled apart, they could autotune to other kernels, and so give other fitness bits
        # (docs/performance.md); a CPU compile has no such choice.
        self.one_compiles_first = self.plan.num_gpus > 0
        self.lost = 0  # workers lost over the pool's life
        self._workers: list[_Worker] = []
        self._last_problem = ""
        self._metrics: dict = {}
        self._grow()

    # --- membership ---------------------------------------------------------------------------------------------
    def target(self) -> int:
        return plan_workers(self.setting, alive_nodes()).count if self.setting == "auto" else self.plan.count

    def scale(self, workers) -> None:
        """A new target (a number or 'auto'): more workers start now; the newest go first when there are too many."""
        self.setting = workers
        self.plan = replace(self.plan, count=plan_workers(workers, alive_nodes()).count)
        while len(self._workers) > self.target():
            ray.kill(self._workers.pop().actor, no_restart=True)
        self._grow()

    def _grow(self) -> None:
        target = self.target()
        if self.one_compiles_first and not self._ready():
            target = min(target, 1)
        while len(self._workers) < target:
            actor = ESWorker.options(**worker_options(self.plan, self.env)).remote(self.cfg)
            self._workers.append(_Worker(actor, actor.info.remote()))

    def _ready(self) -> list[_Worker]:
        return [w for w in self._workers if w.info is not None]

    def _starting(self) -> list[_Worker]:
        return [w for w in self._workers if w.info is None]

    def _drop(self, w: _Worker, problem: str) -> None:
        if w in self._workers:
            self._workers.remove(w)
            self.lost += 1
        self._last_problem = problem
        try:
            ray.kill(w.actor, no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass

    def _check_ready(self, refs) -> None:
        refs, first = set(refs), not self._ready()
        for w in self._starting():
            if w.ready in refs:
                try:
                    w.info = ray.get(w.ready)
                except LOST as err:
                    self._drop(w, _one_line(err))
        if first and self._ready() and self.one_compiles_first:
            self._grow()  # the first ready GPU worker lets the others start

    def _poll(self) -> None:
        refs = [w.ready for w in self._starting()]
        if refs:
            self._check_ready(ray.wait(refs, num_returns=len(refs), timeout=0)[0])

    def wait_ready(self, count: int | None = None, timeout_s: float | None = None) -> int:
        """Block until `count` workers (default: the target) are ready or `timeout_s` (default
        `service.no_worker_timeout_s`) passes, replacing any that die meanwhile; returns how many are ready."""
        count = self.target() if count is None else count
        deadline = time.monotonic() + (self.no_worker_timeout_s if timeout_s is None else timeout_s)
        while len(self._ready()) < count and time.monotonic() < deadline:
            self._grow()
            refs = [w.ready for w in self._starting()]
            if not refs:
                break
            done, _ = ray.wait(refs, num_returns=1, timeout=min(1.0, max(0.0, deadline - time.monotonic())))
            self._check_ready(done)
        return len(self._ready())

    def _need_a_worker(self) -> None:
        if self.wait_ready(1) == 0:
            problem = self._last_problem or (
                f"none could be placed (each asks for {self.plan.num_cpus:g} CPU, {self.plan.num_gpus:g} GPU)")
            raise NoWorkersError(
                f"no ES worker for {self.no_worker_timeout_s:g} s (service.no_worker_timeout_s); last problem: "
                f"{problem}; the newest checkpoint is intact (evoctl resume continues)"
            )

    # --- one generation -----------------------------------------------------------------------------------------
    def evaluate(self, inputs: dict, population: str = BETA) -> np.ndarray:
        """Fitness of the generation whose `inputs` (`Units.es_inputs`) are given, of `population`."""
        t0, lost_before = time.monotonic(), self.lost
        self._grow()
        self._poll()
        if not self._ready():
            self._need_a_worker()
        ref = ray.put(inputs)  # once: every task reads this same object
        pop_size, chunk = population_size(self.cfg, population)
        slices = [_Slice(*s) for s in plan_slices(pop_size, chunk, len(self._ready()))]
        fitness, tasks, used = self._farm(ref, slices, population)
        self._grow()  # replacements start compiling while the driver updates
        self._metrics = {
            "workers": used,
            "worker_tasks": tasks,
            "workers_lost": self.lost - lost_before,
            # Payload each task read through the shared ref (a node fetches it once; its workers share it).
            "bytes_to_workers": tasks * sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(inputs)),
            "bytes_from_workers": fitness.nbytes,
            "es_eval_time_s": time.monotonic() - t0,
        }
        return fitness

    def _farm(self, ref: ray.ObjectRef, slices: list[_Slice], population: str) -> tuple[np.ndarray, int, int]:
        """Hand out the slices to ready workers, one at a time each, until every member has its fitness; a slice
        whose worker dies or hangs goes back in the queue. Returns (fitness, tasks submitted, workers that answered)."""
        pop_size = population_size(self.cfg, population)[0]
        fitness = np.empty((pop_size,) if self.cfg.seeds is None else (len(self.cfg.seeds), pop_size), np.float32)
        todo = deque(slices)
        running: dict[ray.ObjectRef, tuple[_Worker, _Slice, float]] = {}  # task -> (worker, slice, deadline)
        tasks, answered = 0, set()

        def requeue(w: _Worker, s: _Slice, problem: str) -> None:
            self._drop(w, problem)
            if s.attempts + 1 >= MAX_ATTEMPTS:
                raise ServiceError(f"members [{s.start}, {s.start + s.count}) lost {MAX_ATTEMPTS} workers; "
                                   f"last problem: {problem}")
            todo.append(s._replace(attempts=s.attempts + 1))

        while todo or running:
            busy = {w for w, _, _ in running.values()}
            for w in self._ready():
                if todo and w not in busy:
                    s = todo.popleft()
                    task = w.actor.evaluate.remote(ref, s.start, s.count, population)
                    running[task] = (w, s, time.monotonic() + self.worker_timeout_s)
                    tasks += 1
            if not running:  # work left and no ready worker to take it
                self._need_a_worker()
                continue
            # A worker that becomes ready meanwhile can take over a lost slice: wait on readiness too.
            first_deadline = min(d for _, _, d in running.values())
            done, _ = ray.wait(list(running) + [w.ready for w in self._starting()], num_returns=1,
                               timeout=max(0.0, first_deadline - time.monotonic()))
            self._check_ready(done)
            for r in done:
                if r not in running:
                    continue
                w, s, _ = running.pop(r)
                try:
                    fitness[..., s.start:s.start + s.count] = ray.get(r)  # every seed's members of the slice
                    answered.add(w)
                except LOST as err:
                    requeue(w, s, _one_line(err))
            now = time.monotonic()
            for r, (w, s, deadline) in list(running.items()):
                if now >= deadline:  # hung: treated as dead
                    del running[r]
                    requeue(w, s, f"no answer within service.worker_timeout_s = {self.worker_timeout_s:g} s")
        return fitness, tasks, len(answered)

    # --- reporting and shutdown ---------------------------------------------------------------------------------
    def metrics(self) -> dict:
        """The last generation's numbers (logged with its ES metrics)."""
        return dict(self._metrics)

    def worker_info(self) -> list[dict]:
        """pid and node of each ready worker."""
        return [dict(w.info) for w in self._ready()]

    def close(self) -> None:
        for w in self._workers:
            try:
                ray.kill(w.actor, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self._workers = []
