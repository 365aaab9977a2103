# compo collect: behaviour agents write <data.root>/<dataset>/<Task>/data.hdf5.
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null

# all | [IIWA_Box_None_Push, ...] | a split file (all its tasks) | train | test: those tasks of
# the split the config names (split=, or sampling, element and split_seed)
tasks: all
transitions_per_task: 1000000   # rows per task
workers: 1                      # processes collecting different tasks at once
shards: 1                       # per-task sweeps: `-m shards=8 shard=range(0,8)`, one job each,
shard: 0                        # collecting every shards-th task from this one
