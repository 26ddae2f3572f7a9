# What EvoControl is for, at a budget a laptop (or 2 CPU cores) finishes in minutes: the Safety Critical Reacher
# (appendix E.3), where an unseen object blocks the arm in a quarter of the episodes and contact is penalised. A
# policy that acts every 16 steps through a fixed PD controller reacts to the contact late; EvoControl's evolved
# 500 Hz controller can react at once. The baseline, trained the same way:
#   evoctl train configs/safety_reacher-laptop.yaml --set method=pd_position --run-dir runs/safety-pd
# For the paper's budget (Table 4) use configs/safety_reacher.yaml on a GPU.
env: safety_reacher
method: evocontrol
variant: full_state
seed: 0
ppo:
  total_steps: 204800
  num_envs: 64
  num_steps: 16
  num_minibatches: 4
es:
  sections: 4
  generations: 8
  pop_size: 64
  rollouts: 4
  chunk: 32
