# compo demo: split, collect, train, eval, report, small (a few minutes on 2 cores).
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null

demo:
  out: ${paths.runs}/demo          # everything the demo writes goes below this folder
  tasks: [Panda_Box_None_Push, Jaco_Plate_GoalWall_Shelf]   # training tasks (collected)
  test_tasks: [Panda_Plate_GoalWall_Push]                  # zero-shot tasks (evaluated only)
  transitions_per_task: 2000       # warmstart rows per task (per-task SAC)
  train_steps: 200                 # updates per algorithm
  algos: [bc, iql, cp_bc]
