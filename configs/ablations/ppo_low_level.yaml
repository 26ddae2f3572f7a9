# Appendix J.1 (Table 8): EvoControl (Full State) on Reacher 1D with beta_NN trained by PPO at 500 Hz instead of
# PGPE. The paper's budget: rho trained for 1M high-level steps (K = 8 sections, F.1's PPO), beta_NN for
# 1M x G = 16M low-level steps with the same PPO hyperparameters (low_ppo.total_steps: null means exactly that),
# spread over the 7 sections at alpha < 1. Sized for one GPU.
env: reacher1d
method: evocontrol
variant: full_state
low_level: ppo
seed: 0
