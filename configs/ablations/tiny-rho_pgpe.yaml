# CI-sized J.8 run: rho trained by PGPE over a fixed PD position controller on Reacher 1D (tests/test_rho_pgpe.py).
env: reacher1d
method: pd_position
high_level: pgpe
seed: 0
control:
  episode_steps: 96
ppo:  # with high_level: pgpe only rho's network width is read (and num_envs sizes the unused PPO env batch)
  num_envs: 2
  num_steps: 16
  num_minibatches: 1
  hidden: 32
es:
  sections: 2
rho_es:
  generations: 2
  pop_size: 8
  rollouts: 1
  chunk: 4
eval:
  episodes: 8
