# Behaviour cloning (d3rlpy semantics): deterministic policy, action = tanh(network output),
# MSE to the dataset actions.
kind: bc
learning_rate: 1.0e-3
adam_betas: [0.9, 0.999]
adam_eps: 1.0e-8
steps: 50000          # gradient updates
