# The J.1 ablation (beta_NN trained by PPO at 500 Hz) at configs/tiny.yaml's sizes: what the tests run.
env: reacher1d
method: evocontrol
variant: full_state
low_level: ppo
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
low_ppo:
  total_steps: 3072  # 2 updates of 16 envs x 32 low-level steps in each of the 3 sections at alpha < 1
  num_envs: 16
  num_steps: 32
  num_minibatches: 2
  update_epochs: 2
  hidden: 32
es:  # tiny.yaml's (only sections and hidden matter here): rho's PPO programs are then tiny.yaml's
  sections: 4
  generations: 2
  pop_size: 8
  rollouts: 2
  hidden: 16
  chunk: 4
eval:
  episodes: 8
  every: 0  # as tiny.yaml: no learning curve (its evaluation compiles apart); tests/test_low_ppo.py turns it on
