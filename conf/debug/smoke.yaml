# @package _global_
# compo collect in about a minute: 2 tasks × 2,000 transitions (CI and quick checks). The PPO run
# behind expert/medium/medium-replay gets one 2,000-step epoch, so no task reaches its target and
# the datasets come from the best snapshots, marked threshold_reached: false.
# Offered to compo collect only: the other commands have no tasks and transitions_per_task.
tasks: [Panda_Box_None_Push, Jaco_Plate_GoalWall_Shelf]
transitions_per_task: 2000
behaviour:
  steps: 2000
