# Appendix J.3.2 (Tables 15-19): a baseline trained for as many *sequential* low-level env steps as EvoControl:
# 1M x 16 + 8 x 8 x 1000 (members and rollouts run in parallel, so budget_pop_size does not change it), i.e.
# 1,004,000 rho steps at G = 16. The paper's EvoControl rows use es_pop_size = budget_pop_size with the default
# rollouts: --set method=evocontrol budget=rho_steps budget_pop_size=null es.pop_size=16
env: reacher1d
method: pd_position
budget: sequential_steps
budget_pop_size: 16
