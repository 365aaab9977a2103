# The 16-module network: modules chained obstacle -> object -> objective -> robot, one of four
# per axis picked by the task's one-hot ids. `hidden` are a module's layer widths; the first
# `interface_depth` layers see only the module's own observation block, the rest also the
# previous module's output (-1: no own-input layers).
name: compositional
activation: relu
init: rlkit           # hidden U(±1/√out_features), bias 0.1, last layer U(±3e-3); or torch
modules:
  obstacle: {hidden: [32], interface_depth: -1}
  object: {hidden: [32, 32], interface_depth: 1}
  objective: {hidden: [64, 64, 64], interface_depth: 2}
  robot: {hidden: [64, 64, 64], interface_depth: 3}
