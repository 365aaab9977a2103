# @package _global_
# Tiny sizes for smoke runs; only overrides keys that exist in every config.
algo:
  steps: 50
behaviour:
  steps: 2000
env:
  horizon: 50
