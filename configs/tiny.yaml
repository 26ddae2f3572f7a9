# A CI-sized EvoControl run: the same code paths as the paper's budget, shrunk to seconds of compute.
env: reacher1d
method: evocontrol
variant: full_state
seed: 0
control:
  episode_steps: 96
ppo:
  total_steps: 2048
  num_envs: 16
  num_steps: 16
  num_minibatches: 2
  update_epochs: 2
  hidden: 32
es:
  sections: 4
  generations: 2
  pop_size: 8
  rollouts: 2
  hidden: 16
  chunk: 4
eval:
  episodes: 8
  every: 0  # no learning curve here (its evaluation compiles apart); its tests turn it on
