# compo train: one offline agent on the train tasks of a split.
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null

train:
  steps: ${algo.steps}       # total updates; --resume continues up to it
  batch_per_task: 256        # batch = #train tasks (expert tasks included) × this
  balanced: false            # true: the same number of rows from every task in each batch
  log_every: 1000            # updates between metrics.csv rows
  checkpoint_every: 10000    # updates between checkpoints (also at the end, Ctrl-C, SIGTERM)
  eval_every: null           # updates between online rollouts (eval_return, eval_success)
  eval_tasks: 4              # first train tasks rolled out, one window of env.horizon each
  obs_dtype: float32         # float16 halves the observations' memory
  cache_dir: null            # memory-mapped .npy cache, for data larger than RAM
  bf16: false                # bfloat16 autocast
  compile: false             # torch.compile the networks
  threads: null              # torch threads (null: one per CPU this process may use)
