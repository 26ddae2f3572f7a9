"""The Ray executor: joins (or starts) Ray, and runs a training run's heavy units on actors.

The state machine itself runs in the driver, through `Run.train`, exactly as in-process; this executor
(evoctl.training.executor's protocol) does its two kinds of heavy work: a generation's population on the ES worker
pool, and PPO updates on the learner. Checkpoints and metrics are written by the driver, so losing any actor loses
no state.

Ray: `--address`, else `service.address`, else RAY_ADDRESS joins that cluster (under `ray job submit` RAY_ADDRESS
is set); otherwise a local Ray sized to this machine starts, its dashboard bound to `service.dashboard_host`
(127.0.0.1 unless asked otherwise). That local Ray is for this process only: every one of its processes (GCS,
raylet, workers, agents) listens on loopback, and it takes only a token made for this run (Ray's token
authentication), held in this process's environment (inherited by Ray's processes), never written to a file.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import socket
import warnings

import ray
import ray._private.ray_constants as ray_constants
from ray._raylet import AuthenticationTokenLoader

from evoctl.runtime.units import BETA, populations, units_for
from evoctl.service.errors import ServiceError
from evoctl.service.learner import RemoteLearner
from evoctl.service.workers import ESWorkerPool
from evoctl.training.executor import EVALUATE_UNIT, LOW_PPO_UNIT, PPO_UNIT


def resolve_address(cfg, address: str | None = None) -> str | None:
    return address or cfg.service.address or os.environ.get("RAY_ADDRESS") or None


def _unreachable(address: str, timeout_s: float = 5.0) -> bool:
    """A HOST:PORT nobody answers on (Ray itself would retry it for minutes); other forms are left to Ray."""
    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():
        return False
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
        return False
    except OSError:
        return True


# The environment of the local Ray this process started, and what it replaced (restored by `disconnect`).
_LOCAL_ENV_SAVED: dict[str, str | None] | None = None


@contextlib.contextmanager
def _loopback_node():
    """Ray's own switch for a machine-local cluster (its default on macOS and Windows): the node's address is
    127.0.0.1, so the GCS, raylet, workers and agents bind loopback only. Read by this process while `ray.init`
    starts the node, and by the processes it starts (from the environment)."""
    saved, saved_env = ray_constants.ENABLE_RAY_CLUSTER, os.environ.get(ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR)
    ray_constants.ENABLE_RAY_CLUSTER = False
    os.environ[ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR] = "0"
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved
        _set_env(ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR, saved_env)


def _set_env(name: str, value: str | None) -> None:
    if value is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = value


def _use_run_token() -> None:
    """Token authentication with a fresh token for this run: RAY_AUTH_TOKEN outranks RAY_AUTH_TOKEN_PATH and
    ~/.ray/auth_token, so no file holds it."""
    global _LOCAL_ENV_SAVED
    new = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    if _LOCAL_ENV_SAVED is None:  # else still ours, from a start that did not end in `disconnect`
        _LOCAL_ENV_SAVED = {name: os.environ.get(name) for name in new}
    os.environ.update(new)
    AuthenticationTokenLoader.instance().reset_cache()  # a token loaded earlier in this process is not this one


def disconnect() -> None:
    """Shut down Ray; after a local Ray `connect` started, the environment it set is restored."""
    global _LOCAL_ENV_SAVED
    ray.shutdown()
    if _LOCAL_ENV_SAVED is not None:
        for name, value in _LOCAL_ENV_SAVED.items():
            _set_env(name, value)
        _LOCAL_ENV_SAVED = None
        AuthenticationTokenLoader.instance().reset_cache()


def connect(cfg, address: str | None = None) -> bool:
    """Join or start Ray (a session already open in this process is kept). True when this call started it."""
    if ray.is_initialized():
        return False
    address = resolve_address(cfg, address)
    if address and _unreachable(address):
        raise ServiceError(f"cannot reach Ray at {address} (nothing answers there; is the head up?)")
    try:
        with warnings.catch_warnings():
            # Ray's processes are fork+exec'd: JAX's threads in this process are not inherited.
            warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
            if address:
                ray.init(address=address)
            else:
                _use_run_token()
                with _loopback_node():
                    # "local": always a new Ray of this run's own, never a cluster `ray start` left on this host
                    # (ray.init would join that one, under another token and off loopback).
                    ray.init(address="local", dashboard_host=cfg.service.dashboard_host)
    except (ConnectionError, RuntimeError, ValueError) as err:
        if not address:
            disconnect()
        where = address or "a local Ray"
        raise ServiceError(f"cannot start or join Ray ({where}): {' '.join(str(err).split())[:200]}") from None
    return True


class RayExecutor:
    """ES generations (beta_NN's, or rho's under `high_level: pgpe`) on the worker pool; PPO updates (rho's, and
    beta_NN's under `low_level: ppo`) on the learner actor (without one, in the driver). A run without a population
    to score (a PPO baseline, or `low_level: ppo` with rho by PPO) starts no pool."""

    def __init__(self, pool: ESWorkerPool | None, learner: RemoteLearner | None = None, owns_ray: bool = False,
                 cfg=None):  # cfg: the run's (default: the pool's)
        self.pool = pool
        self.learner = learner
        self.units = units_for(pool.cfg if cfg is None else cfg)
        self.local_units = frozenset() if learner is not None else frozenset({PPO_UNIT, LOW_PPO_UNIT})
        assert EVALUATE_UNIT not in self.local_units
        self._owns_ray = owns_ray

    @classmethod
    def start(cls, cfg, workers=None, address: str | None = None, learner: bool = True) -> "RayExecutor":
        """Join or start Ray (`address`, else the config's), then start the workers (`workers`, default
        `service.workers`) and the learner; both start compiling at once, in their own processes."""
        owns_ray = connect(cfg, address)
        gpu = ray.cluster_resources().get("GPU", 0) > 0
        pool = ESWorkerPool(cfg, workers) if populations(cfg) else None
        # A PGPE-trained rho has no PPO update to run; beta_NN's PPO (low_level: ppo) runs on the learner too.
        learner = learner and (cfg.high_level == "ppo" or units_for(cfg).ec.schedule.low_ppo)
        return cls(pool, RemoteLearner(cfg, gpu) if learner else None, owns_ray, cfg)

    def evaluate(self, state, population: str = BETA):
        return self.pool.evaluate(self.units.es_inputs(state, population), population)

    def ppo_update(self, state):
        return self.learner.update(state) if self.learner is not None else self.units.ppo_update(state)

    def low_level_update(self, state):
        return self.learner.update(state, low=True) if self.learner is not None else self.units.low_level_update(state)

    def metrics(self) -> dict:
        return self.pool.metrics() if self.pool is not None else {}

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        if self.learner is not None:
            self.learner.close()
        if self._owns_ray:
            disconnect()
