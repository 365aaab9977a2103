# @package _global_
# The paper's restricted table, expert data: per element, 1 train task with it + 55 without and
# zero-shot on the other 63 with it; IIWA, PickPlace, Hollowbox and ObjectWall, each BC, IQL,
# CP-BC and CP-IQL × seeds 0-2 (48 jobs): `compo train -m experiment=restricted`, then `compo eval
# -m experiment=restricted`. One element's 12 jobs: add element=IIWA (a command-line value wins
# over the preset's list); without -m, a single run needs element= too.
defaults:
  - _self_        # first: the swept element varies slowest, one table block after another
  - paper_sweep
  - override /dataset: expert
  - override /sampling: restricted

hydra:
  sweeper:
    params:
      element: IIWA,PickPlace,Hollowbox,ObjectWall
