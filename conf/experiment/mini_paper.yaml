# @package _global_
# The paper in miniature (BENCHMARKS.md "Paper in miniature"): noisy scripted-expert data on the
# 32 train tasks of the smallscale Box split (split seed 0), zero-shot on the other 32 Box tasks.
# BC, IQL, CP-BC and CP-IQL × seeds 0-2 (12 jobs), with smaller batches and fewer updates than
# the paper so that the whole table fits a 2-core workstation (scripts/bench_mini_paper.py runs
# every stage):
#   compo collect --dataset scripted experiment=mini_paper tasks=train transitions_per_task=10000
#   compo train -m experiment=mini_paper train.batch_per_task=32
#   compo eval -m experiment=mini_paper episodes=2
#   compo report
defaults:
  - paper_sweep
  - override /dataset: scripted
  - override /sampling: smallscale

element: Box
split_seed: 0       # one task list for every seed, so one collection serves the whole table
behaviour:
  noise: 0.1        # the scripted expert's action noise, for diverse data
algo:
  steps: 10000      # updates per agent (the paper: 300,000)
