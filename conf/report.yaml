# compo report: paper-style tables and a figure from every evaluated run below `runs`.
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null

runs: null    # folder of run directories to collect (null: paths.runs); `compo report DIR` sets it
out: null     # where results.{csv,md,tex,png} and missing.txt go (null: <runs>/report)
