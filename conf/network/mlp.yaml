# The paper's non-compositional network.
name: mlp
hidden_sizes: [256, 256]
activation: relu
