# @package _global_
# Where datasets and runs live. A machine with other folders gets its own option beside this one
# (conf/paths/<name>.yaml, then paths=<name>); single folders: data.root=... paths.runs=...
data:
  root: data          # dataset root: <data.root>/<dataset folder>/<Task>/data.hdf5
paths:
  runs: runs          # runs, evaluations, sweeps: the layout is in compo_offline/runs.py
