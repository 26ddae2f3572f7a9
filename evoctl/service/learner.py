"""The PPO learner: an actor that runs the PPO phase's updates (`Units.ppo_update`, the very unit the in-process
run calls), and under `low_level: ppo` beta_NN's (`Units.low_level_update`), on the state it is sent, and sends
the new state back. It holds nothing between calls, so it
can be restarted, or the call retried, with the same bits; on a GPU cluster it is where the GPU work of PPO runs
while the driver stays on a CPU.

The PPO and ES phases never overlap, so the learner takes no CPU of its own and, on GPUs, the share of a GPU that
an ES worker leaves (`1 - WORKER_GPUS`).
"""

from __future__ import annotations

import jax
import ray

from evoctl.learn.evocontrol import EvoState
from evoctl.runtime.environment import actor_env
from evoctl.runtime.units import units_for
from evoctl.service.errors import ServiceError
from evoctl.service.workers import WORKER_GPUS


def learner_options(gpu: bool) -> dict:
    """The learner's Ray options: no CPU of its own and, on GPUs, what an ES worker leaves of one."""
    return {"num_cpus": 0, "num_gpus": (1.0 - WORKER_GPUS) if gpu else 0,
            "runtime_env": {"env_vars": actor_env(gpu, single_thread=False)}}  # it runs alone: let it use the cores


@ray.remote(max_restarts=3, max_task_retries=3)  # an update is a pure function of its input: retrying is safe
class PPOLearner:
    def __init__(self, cfg):
        self.units = units_for(cfg)
        # Compile now, from shapes (or load the stored program): a learner that answers is ready to update.
        shapes = lambda: (self.units.state_shapes(),)
        compiles = [] if self.units.ec.rho_by_pgpe else self.units.ppo_update.compile_in_background(shapes)
        if self.units.ec.schedule.low_ppo:
            compiles.append(self.units.low_level_update.compile_in_background(shapes))
        for compiled in compiles:
            compiled.result()

    def update(self, state, low: bool = False):
        """(state, metrics) after one PPO update, of rho or (`low`) of beta_NN; numpy in, numpy out (no jax.Array
        crosses the object store)."""
        unit = self.units.low_level_update if low else self.units.ppo_update
        new_state, metrics = unit(jax.device_put(state))
        return jax.device_get((new_state, metrics))


class RemoteLearner:
    """The driver's side: `update(state, low) -> (state, metrics)`, as `Units.ppo_update` (`Units.low_level_update`
    with `low`)."""

    def __init__(self, cfg, gpu: bool):
        self.timeout_s = cfg.service.worker_timeout_s
        self.actor = PPOLearner.options(**learner_options(gpu)).remote(cfg)

    def update(self, state: EvoState, low: bool = False):
        ref = self.actor.update.remote(jax.device_get(state), low)
        try:
            new_state, metrics = ray.get(ref, timeout=self.timeout_s)
        except ray.exceptions.GetTimeoutError:
            raise ServiceError(f"the PPO learner gave no answer within service.worker_timeout_s = "
                               f"{self.timeout_s:g} s; the newest checkpoint is intact") from None
        except ray.exceptions.RayActorError as err:
            raise ServiceError(f"the PPO learner was lost ({' '.join(str(err).split())[:200]}); "
                               "the newest checkpoint is intact") from None
        return jax.device_put(new_state), metrics

    def close(self) -> None:
        ray.kill(self.actor, no_restart=True)
