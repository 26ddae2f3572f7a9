# Appendix J.8 (Tables 26-27), version A, "Neuroevolution (1M rho steps)": rho trained by PGPE instead of PPO,
# es_rollouts 1, K 8, population 256, 8 generations per section: 8 x 8 x 256 episodes of 62.5 rho steps = 1.02M
# rho steps. Inside EvoControl: the low level is still beta_NN evolved by PGPE with the paper's sizes (es.*).
env: reacher1d
method: evocontrol
high_level: pgpe
ppo:
  num_envs: 8  # PPO's env batch is not used by a PGPE-trained rho: kept small, it keeps the state small
  num_minibatches: 1
es:
  sections: 8
rho_es:
  generations: 8
  pop_size: 256
  rollouts: 1
