# Keys shared by every subcommand, so that the commands compose (one override means the same
# thing to `split`, `collect`, `train`, `eval` and `report`).
defaults:
  # network and behaviour first: the algo and dataset options override them (cp_*, warmstart)
  - network: mlp
  - behaviour: ppo
  - dataset: expert
  - sampling: uniform
  - algo: bc
  - env: composuite
  - paths: default
  - hydra: default

element: null         # held / restricted element for sampling=restricted|smallscale (e.g. IIWA)
seed: 0               # experiment seed: split choice, initialisation and data sampling
split_seed: ${seed}   # split list seed; as in the paper, the experiment seed picks it
split: null           # a split file, or published:default/<k> (the paper's lists); overrides sampling and split_seed
device: auto          # auto (CUDA when available, else CPU) | cpu | cuda | cuda:<n>
