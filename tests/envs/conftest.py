"""Tasks the environment tests share (`build_env`, in tests/conftest.py, builds each once)."""

from __future__ import annotations

# Four tasks that together hold each of the 16 elements once.
COVERING_TASKS = (
    "IIWA_Box_None_PickPlace",
    "Jaco_Dumbbell_GoalWall_Push",
    "Kinova3_Plate_ObjectDoor_Shelf",
    "Panda_Hollowbox_ObjectWall_Trashcan",
)
