# Appendix J.3.1 (Tables 10-14): a baseline trained for as many low-level env steps as EvoControl with
# es_rollouts 1 and es_pop_size = budget_pop_size: 1M x 16 + 8 x 8 x budget_pop_size x 1000 low-level steps, i.e.
# that over the method's G rho steps (1,064,000 at 16 for pd_position; torque_hf: G = 1). The paper sweeps
# budget_pop_size 16, 32, 64, 128, 256 (--set budget_pop_size=32) and the baselines (--set method=pd_delta, ...).
# The matched EvoControl run: --set method=evocontrol budget=rho_steps budget_pop_size=null es.pop_size=16
env: reacher1d
method: pd_position
budget: low_level_steps
budget_pop_size: 16
es:
  rollouts: 1  # the matched EvoControl run's, as J.3.1 sets it
