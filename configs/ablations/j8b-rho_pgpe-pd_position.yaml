# Appendix J.8 (Tables 26-27), version B, "Neuroevolution (same as EvoControl low-level)": rho trained by PGPE with
# the sizes of EvoControl's low-level ES: es_rollouts 16, K 8, population 512, 8 generations per section
# (8 x 8 x 512 x 16 episodes), over the fixed pd_position controller (--set method=... for the other rows).
env: reacher1d
method: pd_position
high_level: pgpe
ppo:
  num_envs: 8  # PPO's env batch is not used by a PGPE-trained rho: kept small, it keeps the state small
  num_minibatches: 1
es:
  sections: 8
rho_es:
  generations: 8
  pop_size: 512
  rollouts: 16
