# @package _global_
# compo collect in about a minute: 2 tasks × 2,000 transitions (CI and quick checks).
tasks: [Panda_Box_None_Push, Jaco_Plate_GoalWall_Shelf]
transitions_per_task: 2000
