# EvoControl (Full State) on brax's inverted_double_pendulum at 500 Hz, at the paper's budget (appendices E.1, F-G): 1M rho steps,
# K = 8 sections, PGPE population 512 x 16 rollouts x 8 generations a section. Sized for one GPU.
# Other methods: --set method=pd_position (etc.); a few CPU-sized units: configs/tiny.yaml --set env=inverted_double_pendulum.
env: inverted_double_pendulum
method: evocontrol
variant: full_state
seed: 0
