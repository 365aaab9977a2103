# compo demo: split, collect, train, eval, report, small (a few minutes on 2 cores).
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null

demo:
  out: ${paths.runs}/demo          # everything the demo writes goes below this folder
  dataset: scripted                # scripted (noisy expert episodes) | warmstart (per-task SAC)
  noise: 0.1                       # the scripted expert's action noise (std per action entry)
  tasks: [Panda_Box_None_Push, IIWA_Box_None_PickPlace]  # training tasks (collected)
  test_tasks: [Panda_Box_None_PickPlace]   # zero-shot: the robot of one, the objective of the other
  transitions_per_task: 20000      # rows per task (40 episodes of 500 steps)
  train_steps: 8000                # updates per algorithm
  episodes: 4                      # evaluation episodes per task
  workers: 2                       # env processes of the collection
  algos: [bc, cp_bc]               # any of conf/algo (e.g. [bc, iql, cp_bc]; each adds ~1-2 min)
