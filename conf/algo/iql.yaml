# Implicit Q-learning (Kostrikov et al., 2022) with d3rlpy 1.1.1 defaults, which the paper's code
# ran. The paper's table lists 4e-3 for the learning rates: use experiment=iql_table_lr for that.
kind: iql
actor_learning_rate: 3.0e-4
critic_learning_rate: 3.0e-4   # also the value function's
adam_betas: [0.9, 0.999]
adam_eps: 1.0e-8
gamma: 0.99
tau: 0.005            # soft target update rate
n_critics: 2
expectile: 0.7
weight_temp: 3.0      # advantage weight exp(weight_temp * A) ...
max_weight: 100.0     # ... clipped at max_weight
steps: 300000         # gradient updates
