"""A scripted expert for the 256 tasks: reactive waypoints, damped-least-squares joint deltas.

The controller is composed from the task's elements (`task_script`):
- object → grasp (`GRASPS`): Box between the fingers from above; Hollowbox from inside (the
  closed fingers go into the cup and open against its walls); Dumbbell's bar from the robot's
  side, the hand tilted 58° so the fingers pass under the top disc and that approach turned 30°
  about the vertical (the Panda's wrist reaches the tilt only so; per arm and obstacle
  `DUMBBELL_SIDE_YAW`, and unturned behind the door beyond `DOOR_FAR_Y`), or, with an obstacle and
  for every objective but the Shelf (and for the Panda's Push without one), the Dumbbell
  pushed over first (the closed hand against its top disc, along +y: `PUSH_TURN`) and its
  lying bar taken from above between the discs, the hand upright and turned across the bar
  (`TOPPLED_OBJECTIVES`; with the GoalWall the Panda's leaning away from it, `GOAL_WALL_LEAN`);
  Plate: the disc's −y rim pinched with the hand tilted 40° towards +y
  (28° on the Jaco, other tilts for some tasks: `PLATE_TASK_TILT`; for some arms and obstacles
  that rim turned towards the robot, `PLATE_RIM_YAW`, and for the GoalWall's Push away from it,
  `PLATE_PUSH_RIM_YAW`; behind an object wall or door, for some arms, the +y rim with the hand
  tilted towards −y: `PLATE_GOAL_RIM`), where the disc turns in the fingers until it lies along
  them (`HELD_TURN`), so it is carried tilted, and levelled for the shelf;
- obstacle → route: over ObjectWall and ObjectDoor (the door's posts have no lintel) at a
  clearance height while the hand is on the robot's side of them (the Panda's hand leaning
  back 12° there, so that its forearm, which trails the hand, clears the wall's top); over the
  GoalWall's top for PickPlace and Trashcan (round its end the tilted grasps' trailing wrists
  meet the wall, and the detour lies at some arms' reach), around its free end for Push
  (lifting ends its episode) and the Shelf (entered low), passed inside the arm's reach
  (`site_reach`, solved on the kinematic copy below: `PASS_INSIDE_REACH`);
- objective → finish: PickPlace lowers the object into table 2 and holds it there; Trashcan
  opens over the can (the Hollowbox, which does not come off the fingers, is lowered into it);
  Shelf carries the object at the opening's height, the hand tilted 60° towards the shelf so
  its wrist passes under the top block (the Dumbbell, held from the side, turns its tilted hand
  about the vertical until it points into the shelf, the wrist trailing away from the block);
  Push carries it 1 cm over the table to the marker (round the GoalWall's end, in an upright
  hand, as high as its episode allows, the Panda's hand leaning back as behind object walls).

It keeps no state between steps: the phase (push over, reach, close, carry, finish) is decided
from the observation alone, so an env that the pool resets in the same step needs nothing reset
here, and a grasp that slips is simply tried again. The only state is the noise generator.

What it reads: from the observation, the object's position and orientation, the grip site's
position, the finger positions (`robot0_gripper_qpos`) and the left finger's velocity, and the
arm's joint angles as atan2(sin, cos) of the proprio block. Beyond it:
- the task of each env, named at construction, for the fixed positions of the obstacle, goal
  and fixtures (`compo_offline.envs.models`);
- for the Jacobian, a kinematic copy of each robot: the compiled model of the robot's
  `<robot>_Box_None_PickPlace` task, built once per robot and process. Its arm joints are set
  from the observation, then `mj_kinematics`, `mj_comPos` and `mj_jacSite` give the grip site's
  Jacobian and rotation, which only the arm's kinematics decide (`site_reach` runs the
  same copy from the robot's reset pose, within its joint ranges). No env's model or data is read.

Actions: the site motion towards the phase's target (a position, and the hand's rotation: down,
fingers closing along world y, turned by the grasp's or the carry's tilt) is turned into joint
deltas by damped least squares on the 6×7 Jacobian, then into actions `dq / 0.05` (the env's
rad per unit action), scaled down together so that none exceeds 1; the gripper entry is +1 to
close and −1 to open.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from compo_offline.envs.models import (
    BIN1_HALF,
    BIN1_POS,
    BIN2_POS,
    OBJECTS,
    OBSTACLE_POSES,
    OBSTACLES,
    SHELF_POS,
    TRASHCAN_POS,
    ElementShape,
)
from compo_offline.envs.rewards import PUSH_LIFT_HEIGHT
from compo_offline.errors import UserError
from compo_offline.tasks import ACTION_DIM, Task, observation_layout
from compo_offline.tasks import OBSTACLES as TASK_OBSTACLES  # names; models' are shapes

JOINT_DELTA: Final = 0.05  # rad per unit action (the env's JOINT_POSITION output range)
OPEN_FINGER: Final = 0.0115  # left finger joint, opened (its actuator range ends here)
EMPTY_FINGER: Final = -0.0115  # left finger joint, closed on nothing
CLOSED_GAP: Final = -0.0237  # left minus right finger joint, closed on nothing
TABLE_Z: Final = BIN1_POS[2] + 0.02  # top of both tables
# the grip site pointing down, fingers closing along world y (the pose at reset)
SITE_ROTATION: Final = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
DOWN: Final = np.array([0.0, 0.0, -1.0])
POSITION_GAIN: Final = 4.0  # asked-for site motion per metre of position error
ROTATION_GAIN: Final = 0.5  # asked-for rotation per radian of orientation error
DAMPING: Final = 0.05  # damped least squares λ
_DAMPING_6: Final = DAMPING**2 * np.eye(6)
PLATE_TILT: Final = math.radians(40)  # about x
# With the GoalWall, PickPlace runs out of time at 40°: the tilt takes ~200-250 steps, then the
# Plate goes over the wall (0 of 40 windows). At 28° 18 of 40. For the Trashcan only the
# Kinova3 gains (7 → 10 of 10; the IIWA 10 → 7, the others level); the Shelf does worse
PLATE_QUICK_TILT: Final = math.radians(28)
# Per arm, the Plate's tilt everywhere else: the Jaco at 28° (its no-obstacle tasks 34 → 40 of 40
# windows, behind object walls 60 → 78 of 120, the GoalWall's level; at 34°, 27 of 40 without an
# obstacle). The Kinova3 gained 2 windows of 120 at 28° and is left at 40°
PLATE_ARM_TILT: Final = {"Jaco": PLATE_QUICK_TILT}
# Per task (robot, obstacle, objective), the Plate's tilt where it is neither `PLATE_TILT` nor
# the arm's: with the GoalWall, PickPlace at 28° (above), the IIWA's at 24° and the Panda's at
# 30°. At 28° the IIWA's pinch closed slowly (the finger gap 0.023 → 0.015 in 120 steps on seed
# 9): 6 of 10, and 14 of 20 on seeds 10-29; at 24° 9 of 10 and 20 of 20 (9 at 22° and 26°, 8 at
# 20°, 0 at 32°). The Panda: 8 → 10 of 10 at 30° (8 at 32°, 5 at 36°, 4 at 24°), 20 of 20 on
# seeds 10-29 at either. The Jaco's did worse at 24° and 30° (8 → 6 and 7). The IIWA's Shelf
# at the door at 28°: 3 → 10 of 10, 8 → 20 of 20 on seeds 10-29 (at 28° for all its Plate
# tasks, its GoalWall Shelf 10 → 7 and Trashcan 10 → 8). The Jaco's Shelf behind the wall at
# 24°: 8 → 10 of 10, 15 → 17 of 20 on seeds 10-29 (at 20°, 2 of 10; BENCHMARKS.md)
PLATE_TASK_TILT: Final = {
    ("IIWA", "GoalWall", "PickPlace"): math.radians(24),
    ("Panda", "GoalWall", "PickPlace"): math.radians(30),
    ("Jaco", "GoalWall", "PickPlace"): PLATE_QUICK_TILT,
    ("Kinova3", "GoalWall", "PickPlace"): PLATE_QUICK_TILT,
    ("Kinova3", "GoalWall", "Trashcan"): PLATE_QUICK_TILT,
    ("IIWA", "ObjectDoor", "Shelf"): PLATE_QUICK_TILT,
    ("Jaco", "ObjectWall", "Shelf"): math.radians(24),
}
DUMBBELL_TILT: Final = math.radians(58)  # about y: the fingers clear the top disc from 54°
# then about z, the approach turned from +x towards +y: the Panda's wrist reaches the tilt
DUMBBELL_YAW: Final = math.radians(30)
# Behind the ObjectDoor the side grasp (the Dumbbell's Shelf) is turned by where the Dumbbell
# stands: placed beyond this y, past the door opening's centre (y −0.26) from the table's near
# side, it is taken unturned, the trailing wrist passing through the opening; turned 30°, the
# wrist met the door's −y post (Jaco, seed 0). Nearer, it is turned as `DUMBBELL_SIDE_YAW`
# says. Its four tasks, 10 seeds: 7 → 19 of 40 windows (the Jaco 4 → 10, whose far placements
# all failed turned and its near ones unturned; the IIWA 0 → 6; BENCHMARKS.md)
DOOR_FAR_Y: Final = -0.235
# Per (robot, obstacle), the side grasp's turn where it is not `DUMBBELL_YAW`: the IIWA's
# nearer the door 20° (30°: 0 of 4 near seeds; 20°: 3); the Panda's round the GoalWall (its
# Shelf) 45°: 5 → 10 of 10, 8 → 20 of 20 on seeds 10-29 (10 at 50°, 8 at 40°; the Jaco's and
# the Kinova3's did worse at 40°, 9 → 7 and 9 → 8; BENCHMARKS.md)
DUMBBELL_SIDE_YAW: Final = {
    ("IIWA", "ObjectDoor"): math.radians(20),
    ("Panda", "GoalWall"): math.radians(45),
}
SHELF_PITCH: Final = math.radians(60)  # the hand towards the shelf, about x
PLATE_SHELF_TILT: Final = math.radians(85)  # the Plate's carry into the shelf, about x
# carried this far above the shelf's floor (default 1.5 cm). The cup 8 mm: at 1.5 cm its rim
# caught the shelf's bottom block edge on 3 of 10 IIWA seeds; at 8 mm on none (BENCHMARKS.md)
SHELF_CLEARANCE: Final = {"Hollowbox": 0.008}
# Per (robot, object, obstacle), where it is neither: the Jaco's Box round the GoalWall 3.5 cm.
# At 1.5 cm its gripper base met the shelf's top block with its wrist and forearm on the wall,
# the Box 3 mm short of inside (seed 1): 2 of 10, 2 of 20 on seeds 10-29; at 3.5 cm 10 of 10
# and 20 of 20 (5 at 2.5 cm, 0 at 5 cm). At 3.5 cm for every Box and cup Shelf, 28 of the 32
# fell to 4-7 of 10 (BENCHMARKS.md)
SHELF_TASK_CLEARANCE: Final = {("Jaco", "Box", "GoalWall"): 0.035}
# How far inside the arm's reach (`site_reach`, at the carry's height and tilt, in the wall's
# plane) the object passes the GoalWall's end, at least. Beyond their reach, the Kinova3's and
# the Jaco's hands crawled out towards the pass and ran out of time. Push, at the arm's full
# stretch on the table, 3 cm inside (the Kinova3's cup: 9 of 10 at 2 cm, 0 at 1 cm); the Shelf
# at the reach itself (3 cm inside, the Jaco's Box Shelf 10 → 5 of 10; 7.5 mm beyond, its Plate's
# 10 → 5; BENCHMARKS.md)
PASS_INSIDE_REACH: Final = {"Push": 0.03, "Shelf": 0.0}
REACH_STEP: Final = 0.005  # `site_reach` moves its target out this far once the site is on it
REACH_TOLERANCE: Final = 0.002
REACH_STALL: Final = 200  # `site_reach` stops after this many steps with no target reached
DUMBBELL_SHELF_YAW: Final = math.radians(90)  # about z: the tilted wrist trails away from the shelf
MAX_STEP: Final = 0.03  # metres of site motion asked for in one step, at most
MAX_TURN: Final = 0.05  # radians of hand rotation asked for in one step, at most
FINGER_REACH: Final = 0.02  # how far the fingertips reach below the grip site
ALIGNED: Final = math.radians(10)  # the hand's tilt error under which it may take the object
HOVER: Final = 0.06  # height above the grasp point from which the gripper descends
CLEARANCE: Final = 0.03  # margin over walls, rims and fixtures
# how far off the approach line the grip site may be to close (default 6 mm); the Jaco and
# the Kinova3 stop ~1 cm short of the far Plate's rim, which the tilted pinch still holds
AT_GRASP: Final = {"Plate": 0.012}
# how far along the approach line from the grasp point the grip site may be to close (default
# 12 mm). The closed fingers going into the cup rub its walls and creep down the last 2 cm
# (~100 steps on the Jaco); opened up to 2 cm short, the fingers hold the cup up to 8 mm nearer
# its rim. The Shelf keeps 12 mm: at 2 cm the IIWA's ObjectDoor Shelf went from 10 to 8 of 10,
# and more shelf clearance did not bring it back (BENCHMARKS.md)
AT_DEPTH: Final = {
    ("Hollowbox", objective): 0.02 for objective in ("PickPlace", "Push", "Trashcan")
}
# how far from the grasp point the grip site may be while it holds the object (default 2.5 cm).
# The pinched Plate turns in the fingers and its grasp point, 2.5 cm in from the rim, moves away
# with it: at 2.5 cm the fingers opened on a Plate still held (Jaco, no obstacle, seed 8)
HELD_RADIUS: Final = {"Plate": 0.035}
# the object's origin this far above its rest on the table: off it. The fingers then hold it even
# while they move: the pinched Plate turning on in the fingers during the lift set them moving,
# and they opened on a Plate still held (its 64 tasks 497 → 504 of 640 windows, 37 → 41 at
# target; the other objects level; BENCHMARKS.md)
LIFTED: Final = 0.01
# how far short of closed (CLOSED_GAP) the fingers stop on the held object, at least (default
# 4 mm; the cup, opened from inside, 0.8 mm). The Plate's rim leaves the fingers 0.3 mm short of
# closed, so for it a closed gripper at the grasp point counts as holding: if nothing is held,
# the lift leaves the object behind, the grasp point falls out of reach, and the approach
# starts again
HELD_GAP: Final = {"Hollowbox": 0.0008, "Plate": -0.001}
# The Panda's forearm (link 5) sits ~9 cm behind its hand, towards the robot: reaching down
# behind an object wall or door, it met the wall's top. The hand leans back about y (its wrist
# towards +x), which takes the forearm past the wall (Panda Box and Hollowbox with either: 4 →
# 16 of 16 tasks at 3 seeds; 20° and 30° leaned too far, and the other arms fail leaned). It
# leans so too carrying round the GoalWall's end for Push, link 5 then clearing the end (its
# Box 0 → 10 of 10, Dumbbell 0 → 7; BENCHMARKS.md)
WALL_LEAN: Final = {"Panda": math.radians(12)}
# With the GoalWall, the Panda's hand leans about x (its wrist towards −y, away from the wall)
# while it pushes the Dumbbell over and takes the lying bar: link 5, whose housing reaches 13 cm
# towards +y, met the wall's top as the hand reached down to a bar lying 9 cm from it (seeds 1,
# 7, 8). Its PickPlace, Push and Trashcan: 21 → 30 of 30 windows at 15° (12°: 28, 20°: 27, 8°:
# 22, −12°: 5; BENCHMARKS.md)
GOAL_WALL_LEAN: Final = {"Panda": math.radians(15)}
# Behind an object wall or door, these arms pinch the Plate by its rim towards the goal table
# (+y), the hand tilted towards −y, for these objectives. From the −y rim, their trailing wrists
# met the door's far post (IIWA) or ran out of reach with the Plate at the far end of its range
# (y ≈ −0.32: the Jaco and the Kinova3). Measured at 10 seeds (BENCHMARKS.md): the Panda does
# worse from +y (ObjectDoor Push 10 → 0 of 10), the Kinova3's PickPlace and Trashcan stall
# lowering the Plate over table 2 (0 of 4 each), and no arm's Shelf does it (0 of 32 windows at
# 4 seeds: held by that rim, the disc trails the fingers, so the wrist enters the shelf first).
PLATE_GOAL_RIM: Final = {
    "IIWA": ("PickPlace", "Push", "Trashcan"),
    "Jaco": ("PickPlace", "Push", "Trashcan"),
    "Kinova3": ("Push",),
}
# Behind an object wall or door (and the Jaco's with the GoalWall), the Plate pinched by its −y rim
# (not `PLATE_GOAL_RIM`) with the grasp turned about the vertical by this angle, per (robot,
# obstacle): the rim pinched turns towards −x, the robot's side, and the trailing wrist with it. At
# the far end of the Plate's range (x ≈ 0.15, y ≈ −0.32) the Kinova3's elbow straightened ~6 cm
# short of the rim (its PickPlace, Trashcan and Shelf there: 33 → 59 of 60 windows at −20°; at −30°
# its wrist rested on the door: 0 of 30); the Panda's PickPlace and Trashcan behind the wall reached
# the bin too late there (16 → 20 of 20 at −10°; at the door the Panda fell 40 → 9 of 40 windows);
# the Jaco's Shelf 11 → 17 of 20. Measured at 10 seeds (BENCHMARKS.md); the IIWA's Shelf, its only
# −y rim there, gained at most 2 windows (at the door, at +10° or +20°) and is left unturned. The
# Jaco's GoalWall PickPlace and Trashcan 17 → 20 of 20 at −15° (its PickPlace 18 of 20 on seeds
# 10-29, 17 unturned; 9 of 10 at −10° and −20°, 3 at +15°)
PLATE_RIM_YAW: Final = {
    ("Kinova3", "ObjectWall"): math.radians(-20),
    ("Kinova3", "ObjectDoor"): math.radians(-20),
    ("Panda", "ObjectWall"): math.radians(-10),
    ("Jaco", "ObjectWall"): math.radians(-30),
    ("Jaco", "ObjectDoor"): math.radians(-10),
    ("Jaco", "GoalWall"): math.radians(-15),
}
# the object origin's height over which Push's episode ends (`envs.rewards.push_lifted`)
PUSH_LIFT_LIMIT: Final = BIN2_POS["Push"][2] + PUSH_LIFT_HEIGHT
# With the GoalWall, Push carries an object held by an upright hand with its origin this far
# under `PUSH_LIFT_LIMIT`, as high as the episode allows: round the wall's end the arm's links then
# pass it higher. 1 cm over the table, the Panda's link 5 and the Jaco's wrist met the end. Not
# the Plate, whose tilted pinch turns away from the wall instead (`PLATE_PUSH_RIM_YAW`); carried
# as high, the IIWA's ended 3 cm short of the marker (10 → 7 of 10; BENCHMARKS.md)
PUSH_WALL_BELOW_LIMIT: Final = 0.015
# With the GoalWall, Push pinches the Plate's −y rim with the grasp turned about the vertical by
# this angle the other way, towards +x: the wrist, trailing ~13 cm towards −y, then lies past the
# wall's end at the marker (x 0.1, y 0.13). Unturned, the IIWA's link 6 landed on the end on the
# way there (0 of 10); turned 20°, 10 of 10 and 19 of 20 on seeds 10-29 (15°: 9 and 15, 30°: 9,
# 40°: 1). The Jaco's and the Kinova3's do best at 10° and 15° (7 and 5 of 10), and the Panda's
# reaches the rim too late at every turn (0; BENCHMARKS.md)
PLATE_PUSH_RIM_YAW: Final = math.radians(20)
# Per object, the obstacles with which the object, lifted from table 1, already moves towards the
# goal (short of the table's far edge by its radius and the clearance) instead of straight up
# first; never the pushed-over Dumbbell. The Plate's lift to its carry height (over the GoalWall,
# ~36 cm) took ~180 steps of the 500 (its 64 tasks 504 → 518 of 640 windows, 41 → 44 at target).
# The Dumbbell's side grasp gains round the GoalWall (its Shelf: 22 → 33 of 40 windows) and loses
# elsewhere (no obstacle: the Kinova3's Shelf 10 → 2); the Box's and the cup's Shelf and the
# pushed-over Dumbbell lose (1,210 → 1,110 of 1,376 windows in a partial run; BENCHMARKS.md)
MOVED_WHILE_LIFTED: Final = {"Plate": TASK_OBSTACLES, "Dumbbell": ("GoalWall",)}
# The objectives whose carry goes over the GoalWall; Push (lifting ends it) and the Shelf (entered
# low) go round its free end. Round it, the tilted grasps' trailing wrists met the wall (Plate
# Trashcan: 7 of 12 windows round it, 11 of 12 over it), and the Hollowbox's detour out to the
# wall's end lay at the Jaco's and the Kinova3's reach (its 8 tasks: 57 → 76 of 80 windows over
# it, the Box's 80 of 80 either way; BENCHMARKS.md)
LIFTED_OVER: Final = ("PickPlace", "Trashcan")
# Behind an object wall or door the Dumbbell's side grasp has its wrist where the wall is, and
# round or over the GoalWall it trails into the wall or takes too long. With an obstacle the
# upright Dumbbell is pushed over first (its top disc, along +y) and its bar, lying, taken from
# above between the discs, the hand upright and turned across the bar, as the Box. Not for the
# Shelf: the upright hand's wrist meets the shelf's top block, and the side grasp turns to it
TOPPLED_OBJECTIVES: Final = ("PickPlace", "Push", "Trashcan")
# Without an obstacle, only the Panda's Push: its side grasp stopped the bar 6 cm short of the
# goal with joint 6 at its limit (3 of 10 seeds), pushed over it is 10 of 10. The Kinova3 pushes
# over too slowly (10 → 4 of 10), and the other tasks are at 9-10 of 10 with the side grasp
TOPPLED_WITHOUT_OBSTACLE: Final = (("Panda", "Push"),)
DUMBBELL_TOP: Final = 0.045  # the top disc's centre above the Dumbbell's origin (object frame)
# The push's direction: +y, turned towards +x by this angle per arm. Along +y the Kinova3's push
# stalled at the far end of the Dumbbell's range (y ≈ −0.28 to −0.31): the Dumbbell leaned
# (its axis up to ~14° off vertical) and stood back up (ObjectDoor, seed 6). Turned 20° (or
# 30°), its 9 pushed-over tasks with an obstacle: 51 → 80 of 90 windows (the GoalWall Push stays
# at 0). The other arms did worse turned (the Jaco's 9: 68 → 30 at 20°, 0 at −15°; BENCHMARKS.md)
PUSH_TURN: Final = {"Kinova3": math.radians(20)}
# the hand turned about the vertical for the push, so that it is turned across the bar that
# the push lays along +y (the Kinova3's 20° off it) before it comes to take it (the arms turn
# the hand ~0.006 rad a step)
TOPPLE_YAW: Final = math.radians(90)
# the closed fingers' site beside the top disc's rim, this far back from its centre and this far
# below it, so that the fingers press on the disc's edge above their tips (FINGER_REACH below the
# site). Pressed with the tips (the site 1 cm above the centre) the Kinova3's hand stalled on the
# rim: its 9 tasks 32 of 90 windows, 51 at 1 cm below, 0 at 1.5 cm above, 5 at 2 cm below
PUSH_BACK: Final = 0.075
PUSH_HEIGHT: Final = -0.01
# Per (robot, obstacle), the push's height where it is not `PUSH_HEIGHT`: the Panda's at the door
# level with the disc's centre (its Trashcan 8 → 10 of 10, 18 → 20 of 20 on seeds 10-29, its
# PickPlace and Push level; with the GoalWall its PickPlace and Trashcan fell 7 → 6 that way,
# and at 2 cm below every pushed-over task of the Jaco and the Panda probed did worse)
PUSH_HEIGHTS: Final = {("Panda", "ObjectDoor"): 0.0}
# how far from the push's line the hand may stray, across it (in height 1.5 cm) and still push:
# at 1.5 cm the Panda's hand, lagging, left the push and the Dumbbell fell back upright
PUSH_ACROSS: Final = 0.025
PUSH_TO: Final = 0.03  # the site pushes until this far past the top disc's centre
LYING: Final = 0.35  # |the bar axis' z| under which the Dumbbell lies (it falls past ~0.75)
UPRIGHT: Final = 0.75
LYING_GRASP: Final = 0.005  # the grip site above the lying bar's axis


class ScriptedError(UserError):
    """Bad settings for the scripted expert (noise, tasks or observations)."""


@dataclass(frozen=True)
class TaskScript:
    """The waypoints of one task, all in world coordinates.

    `grasp` is the grip site's place relative to the object's origin (object frame), reached
    along the approach axis of `grasp_tilt` (the fingers' direction); `below`
    how far the held object reaches below its origin; `carry_z` the object origin's height for
    moving to the goal; `finish` the object origin's target; `release` whether to open there.
    With `topple`, `grasp` is the grip site's offset from the lying Dumbbell's origin in world
    axes, and the two tilts are those for a bar along y, turned at each step to the bar's yaw.
    """

    task: Task
    grasp: tuple[float, float, float]
    grasp_tilt: np.ndarray  # rotation of the hand from upright (world frame) to take the object
    take: float  # the gripper action that holds the object: +1 closes, −1 opens (from inside)
    carry_tilt: np.ndarray  # the same, while carrying
    below: float
    carry_z: float
    finish: tuple[float, float, float]
    release: bool
    wall_detour_x: float | None  # GoalWall: pass the wall with the object origin at this x
    over_z: float | None  # ObjectWall, ObjectDoor: the grip site's height for reaching over it
    over_wall_z: float | None  # GoalWall crossed over: the carry height until the wall is behind
    topple: bool  # the Dumbbell pushed over first, then taken lying
    rest_z: float  # the object origin's height resting on a table
    far_grasp_tilt: np.ndarray | None  # `grasp_tilt` for the object beyond `DOOR_FAR_Y`

    def grasp_tilt_at(self, obj: np.ndarray) -> np.ndarray:
        """The hand's tilt to take the object where it stands (its origin `obj`)."""
        if self.far_grasp_tilt is not None and obj[1] < DOOR_FAR_Y:
            return self.far_grasp_tilt
        return self.grasp_tilt

    def done(self, obj: np.ndarray) -> bool:
        """Whether the object is where the objective wants it (the env then pays reward 1)."""
        x, y, z = obj
        objective = self.task.objective
        if objective == "PickPlace":
            bx, by, bz = BIN2_POS["PickPlace"]
            return abs(x - bx) < 0.18 and abs(y - by) < 0.15 and z < bz + 0.1
        if objective == "Push":
            return math.hypot(x - self.finish[0], y - self.finish[1]) < 0.02
        if objective == "Shelf":
            return SHELF_POS[1] - 0.13 < y and SHELF_POS[2] + 0.15 < z < SHELF_POS[2] + 0.29
        cx, cy, cz = TRASHCAN_POS
        return abs(x - cx) < 0.07 and abs(y - cy) < 0.07 and z < cz + 0.1

    def carry_target(self, obj: np.ndarray) -> np.ndarray:
        """Where the held object's origin goes next: up, along the route, then to the finish."""
        fx, fy, fz = self.finish
        x, y, z = obj
        carry_z = self.carry_z
        wall_y = OBSTACLE_POSES["GoalWall"][0][1]
        radius = OBJECTS[self.task.object].horizontal_radius
        if self.over_wall_z is not None and y < wall_y + radius + CLEARANCE:
            # down to the carry height once the object is past the wall by the clearance (by
            # twice that, the Jaco's GoalWall PickPlace of the Dumbbell and the Plate and the
            # Kinova3's of the Plate ran out of time over the bin on 3 of 30 windows more)
            carry_z = self.over_wall_z
        if self.wall_detour_x is not None and y < wall_y + radius + CLEARANCE:
            # the wall's far end first, then along it
            if x < self.wall_detour_x - 0.015:
                return np.array([self.wall_detour_x, y, self.carry_z])
            fx, fy = self.wall_detour_x, max(fy, wall_y + 0.1)
        far = math.hypot(fx - x, fy - y) > 0.02
        if far:
            if z < carry_z - 0.02 and math.hypot(fx - x, fy - y) > 0.05:
                moved = MOVED_WHILE_LIFTED.get(self.task.object, ())
                if not self.topple and self.task.obstacle in moved:
                    # up, and on towards the goal short of table 1's far edge
                    short = BIN1_POS[1] + BIN1_HALF[1] - radius - CLEARANCE
                    return np.array([fx, min(fy, max(y, short)), carry_z])
                return np.array([x, y, carry_z])  # lift before moving
            return np.array([fx, fy, carry_z])
        return np.array([fx, fy, fz])


def _wall_extent(obstacle: str) -> tuple[float, float, float]:
    """(plane, far end, top) of an obstacle: its x (object walls) or y (GoalWall) plane in the
    world, the world x where the GoalWall ends, and the height of its top."""
    (px, py, pz), _ = OBSTACLE_POSES[obstacle]
    geom = OBSTACLES[obstacle].geoms[0]
    top = pz + geom.pos[2] + geom.size[2]
    if obstacle == "GoalWall":
        return py, px + geom.pos[0] + geom.size[0], top
    return px, math.inf, top


def _reach_below(
    shape: ElementShape, grasp: tuple[float, float, float], turn: np.ndarray, exact: bool = False
) -> float:
    """How far the object, turned by `turn` about the point `grasp`, reaches below its origin:
    the lowest corner of its bounding box, or (`exact`) of its geoms' corners and rims."""
    if exact:
        points = []
        for geom in shape.geoms:
            centre = np.array(geom.pos, dtype=float)
            if geom.kind == "box":
                signs = np.array(list(itertools.product((-1, 1), repeat=3)))
                points.append(centre + signs * np.array(geom.size))
            else:  # a cylinder along z: its two rims, every 5°
                angle = np.radians(np.arange(0, 360, 5))
                radius, half = geom.size
                for dz in (-half, half):
                    rim = np.stack(
                        [radius * np.cos(angle), radius * np.sin(angle), np.full_like(angle, dz)], 1
                    )
                    points.append(centre + rim)
        outline = np.vstack(points)
    else:
        hr = shape.horizontal_radius
        outline = np.array(list(itertools.product((-hr, hr), (-hr, hr), (shape.bottom, shape.top))))
    turned = (np.vstack([np.zeros(3), outline]) - grasp) @ turn.T
    return float(turned[0, 2] - turned[1:, 2].min())


def task_script(task: Task) -> TaskScript:
    """Compose the script of `task` from its object, obstacle and objective."""
    shape = OBJECTS[task.object]
    rest_z = TABLE_Z - shape.bottom  # the object origin's height on a table
    objective = task.objective
    topple = (
        task.object == "Dumbbell"
        and objective in TOPPLED_OBJECTIVES
        and (task.obstacle != "None" or (task.robot, objective) in TOPPLED_WITHOUT_OBSTACLE)
    )
    grasp, grasp_tilt = GRASPS[task.object]
    held_turn = HELD_TURN.get(task.object, np.eye(3))
    if topple:
        grasp, grasp_tilt = (0.0, 0.0, LYING_GRASP), _turn(2, TOPPLE_YAW)
        held_turn = _turn(0, math.pi / 2)  # the lying bar along y, as the push leaves it
    elif task.object == "Plate":
        tilt = PLATE_TASK_TILT.get(
            (task.robot, task.obstacle, objective), PLATE_ARM_TILT.get(task.robot, PLATE_TILT)
        )
        if tilt != PLATE_TILT:
            grasp_tilt = _turn(0, tilt)
            # the disc taken to lie along the fingers, as measured at 40° (not at the other tilts)
            held_turn = _turn(0, tilt - math.pi / 2)
        rim_yaw = PLATE_RIM_YAW.get((task.robot, task.obstacle))
        if (task.obstacle, objective) == ("GoalWall", "Push"):
            rim_yaw = PLATE_PUSH_RIM_YAW
        if task.obstacle in ("ObjectWall", "ObjectDoor") and objective in PLATE_GOAL_RIM.get(
            task.robot, ()
        ):
            # the same grasp turned half a turn about the vertical: the rim towards the goal table
            half_turn = _turn(2, math.pi)
            grasp = (-grasp[0], -grasp[1], grasp[2])
            grasp_tilt = half_turn @ grasp_tilt @ half_turn.T
            held_turn = half_turn @ held_turn @ half_turn.T
        elif rim_yaw is not None:
            # the grasp turned about the vertical: the rim pinched nearer the robot's side, or
            # (the GoalWall's Push) nearer the table's far side
            yaw = _turn(2, rim_yaw)
            grasp = tuple(yaw @ np.array(grasp))
            grasp_tilt = yaw @ grasp_tilt @ yaw.T
            held_turn = yaw @ held_turn @ yaw.T
    far_grasp_tilt = None
    if task.object == "Dumbbell" and not topple:
        side = _turn(1, -DUMBBELL_TILT)  # `GRASPS`' tilt before its turn
        if (task.robot, task.obstacle) in DUMBBELL_SIDE_YAW:
            grasp_tilt = _turn(2, DUMBBELL_SIDE_YAW[task.robot, task.obstacle]) @ side
        if task.obstacle == "ObjectDoor":
            far_grasp_tilt = side
    upright_hand = topple or task.object in ("Box", "Hollowbox")
    if task.obstacle in ("ObjectWall", "ObjectDoor") and upright_hand:
        grasp_tilt = _turn(1, WALL_LEAN.get(task.robot, 0.0)) @ grasp_tilt
    take = -1.0 if task.object == "Hollowbox" else 1.0
    carry_tilt = grasp_tilt
    if topple and task.obstacle == "GoalWall":
        # to push the Dumbbell over and take the lying bar, not to carry it
        grasp_tilt = _turn(0, GOAL_WALL_LEAN.get(task.robot, 0.0)) @ grasp_tilt
    exact = topple or task.object in HELD_TURN  # turned: the bounding box overstates its reach
    below = _reach_below(shape, grasp, held_turn, exact)
    # what the carried object must clear: table 2's walls, the can, the GoalWall
    tops = [BIN2_POS["PickPlace"][2] + 0.1]
    if objective == "Trashcan":
        tops.append(TRASHCAN_POS[2] + 0.16)
    carry_z = max(tops) + CLEARANCE + below
    release = False
    if objective == "PickPlace":
        bx, by, _ = BIN2_POS[objective]
        finish = (bx, by, rest_z + 0.015)
    elif objective == "Push":
        bx, by, _ = BIN2_POS[objective]
        carry_z = TABLE_Z + below + 0.01
        if task.obstacle == "GoalWall" and upright_hand:
            carry_z = PUSH_LIFT_LIMIT - PUSH_WALL_BELOW_LIMIT
            carry_tilt = _turn(1, WALL_LEAN.get(task.robot, 0.0)) @ carry_tilt
        finish = (bx, by, carry_z)
    elif objective == "Shelf":
        shelf_floor = SHELF_POS[2] + 0.145
        # an upright hand's wrist would hit the shelf's top block: tilt it towards the shelf
        if upright_hand:
            carry_tilt = _turn(0, SHELF_PITCH)
        elif task.object == "Dumbbell":
            carry_tilt = _turn(2, DUMBBELL_SHELF_YAW) @ _turn(1, -DUMBBELL_TILT)
        elif task.object == "Plate":
            # the fingers level, towards the shelf: the disc along them goes in flat, as a tray
            carry_tilt = _turn(0, PLATE_SHELF_TILT)
        below = _reach_below(shape, grasp, carry_tilt @ grasp_tilt.T @ held_turn, exact)
        clearance = SHELF_TASK_CLEARANCE.get(
            (task.robot, task.object, task.obstacle), SHELF_CLEARANCE.get(task.object, 0.015)
        )
        carry_z = shelf_floor + clearance + below
        finish = (SHELF_POS[0], SHELF_POS[1] - 0.1, carry_z)
    elif take > 0:
        release = True
        cx, cy, _ = TRASHCAN_POS
        finish = (cx, cy, carry_z)
    else:
        # a cup held from inside does not come off the closed fingers: lower it into the can,
        # the grip site staying above the can's rim (the env's test for the gripper)
        cx, cy, cz = TRASHCAN_POS
        finish = (cx, cy, cz + 0.09)
    detour = over_wall_z = None
    if task.obstacle == "GoalWall" and objective in LIFTED_OVER:
        over_wall_z = _wall_extent("GoalWall")[2] + CLEARANCE + below
    elif task.obstacle == "GoalWall":
        # low, the arm passes the wall's end only with the hand well (8 cm) beyond it
        table_edge = BIN1_POS[0] + BIN1_HALF[0] - 0.015  # inside table 1's rim
        hr = shape.horizontal_radius
        # and inside the arm's reach at the carry's height and tilt (`PASS_INSIDE_REACH`)
        wall_y, wall_end, _ = _wall_extent("GoalWall")
        reach = site_reach(task.robot, wall_y, carry_z + grasp[2], carry_tilt)
        detour = min(wall_end + hr + 0.08, table_edge - hr, reach - PASS_INSIDE_REACH[objective])
        # the object clear of the end, reach or not (the Jaco's turned Plate Push: 3 of 10 with
        # the disc's radius 2 cm over the end, where its reach would put it; 0 at 1 cm clear)
        detour = max(detour, wall_end + hr + 0.01)
        if objective == "Shelf":
            # into the shelf beside the wall: the tilted hand's wrist trails behind the object
            finish = (detour, finish[1], finish[2])
    over_z = None
    if task.obstacle in ("ObjectWall", "ObjectDoor"):
        over_z = _wall_extent(task.obstacle)[2] + CLEARANCE + FINGER_REACH
    return TaskScript(
        task,
        grasp,
        grasp_tilt,
        take,
        carry_tilt,
        below,
        carry_z,
        finish,
        release,
        detour,
        over_z,
        over_wall_z,
        topple,
        rest_z,
        far_grasp_tilt,
    )


@dataclass(frozen=True)
class _ArmCopy:
    """A kinematic copy of one robot: its compiled model and data, the arm joints' qpos and dof
    addresses, their ranges, the angles at reset, and the grip site's id."""

    model: Any
    data: Any
    qpos: npt.NDArray[np.int64]
    dofs: npt.NDArray[np.int64]
    low: np.ndarray
    high: np.ndarray
    reset_angles: np.ndarray
    site: int


@cache
def _kinematics(robot: str) -> _ArmCopy:
    """The kinematic copy of `robot`, built once per robot and process; `site_jacobian` reuses
    its data (not thread-safe)."""
    import mujoco

    from compo_offline.envs.models import compile_task

    model, parts = compile_task(Task(robot, "Box", "None", "PickPlace"))
    joints = [model.joint(n) for n in parts["robot"].joints]
    low, high = np.array([model.jnt_range[j.id] for j in joints]).T
    return _ArmCopy(
        model,
        mujoco.MjData(model),
        np.array([j.qposadr[0] for j in joints]),
        np.array([j.dofadr[0] for j in joints]),
        low,
        high,
        np.asarray(parts["robot"].init_qpos, dtype=np.float64),
        model.site(parts["gripper"].important_sites["grip_site"]).id,
    )


def site_jacobian(robot: str, joint_angles: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """The grip site's 6×7 Jacobian (translation rows, then rotation) and its rotation matrix."""
    import mujoco

    arm = _kinematics(robot)
    arm.data.qpos[arm.qpos] = joint_angles
    mujoco.mj_kinematics(arm.model, arm.data)
    mujoco.mj_comPos(arm.model, arm.data)
    jac = np.zeros((6, arm.model.nv))
    mujoco.mj_jacSite(arm.model, arm.data, jac[:3], jac[3:], arm.site)
    return jac[:, arm.dofs], arm.data.site_xmat[arm.site].reshape(3, 3).copy()


def site_reach(robot: str, y: float, height: float, tilt: np.ndarray) -> float:
    """How far from the robot (world x) the grip site reaches at (y, `height`), the hand turned
    by `tilt` from upright: the farthest x to which `joint_action`, run on the kinematic copy
    from the reset pose, brings it within `REACH_TOLERANCE` and the hand within `ALIGNED`.
    A pose it cannot bring the site to even at x 0 raises `ScriptedError`."""
    return _site_reach(robot, round(y, 6), round(height, 6), tuple(np.round(tilt, 9).ravel()))


@cache
def _site_reach(robot: str, y: float, height: float, tilt: tuple[float, ...]) -> float:
    arm = _kinematics(robot)
    limited = arm.high > arm.low
    target_rotation = np.array(tilt).reshape(3, 3) @ SITE_ROTATION
    angles = arm.reset_angles.copy()
    target = np.array([0.0, y, height])  # x 0: the near half of table 1, within every arm's reach
    reached, stalled = -math.inf, 0
    while stalled < REACH_STALL:
        jac, rotation = site_jacobian(robot, angles)
        site = arm.data.site_xpos[arm.site].copy()
        close = math.dist(site, target) < REACH_TOLERANCE
        if close and _angle(rotation, target_rotation) < ALIGNED:
            reached, stalled = float(target[0]), 0
            target[0] += REACH_STEP
        stalled += 1
        # the asked-for motion scaled to the error itself: the copy, unlike the env's arm, does
        # not lag its targets, and at POSITION_GAIN times the error it would overshoot
        action = joint_action(jac, rotation, site, target, target_rotation)
        angles += JOINT_DELTA / POSITION_GAIN * action
        angles[limited] = np.clip(angles[limited], arm.low[limited], arm.high[limited])
    if not math.isfinite(reached):
        raise ScriptedError(
            f"{robot}'s grip site does not reach (0, {y}, {height}) with the hand at the asked "
            "tilt: no reach to measure"
        )
    return reached


def _quat_matrix(xyzw: np.ndarray) -> np.ndarray:
    import mujoco

    matrix = np.empty(9)
    quat = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    mujoco.mju_quat2Mat(matrix, quat / math.hypot(*quat))
    return matrix.reshape(3, 3)


def _turn(axis: int, angle: float) -> np.ndarray:
    """The rotation by `angle` about world axis `axis` (0: x, 1: y, 2: z)."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    turn = np.eye(3)
    turn[i, i], turn[i, j], turn[j, i], turn[j, j] = c, -s, s, c
    return turn if axis != 1 else turn.T


# Per object: the grip site's place on it (object frame) and the hand's tilt from upright.
GRASPS: Final[dict[str, tuple[tuple[float, float, float], np.ndarray]]] = {
    "Box": ((0.0, 0.0, 0.005), np.eye(3)),
    # from inside: the closed fingers go into the cup and open against its walls (the cup is
    # wider than the open fingers, and a wall too thin for the closed ones to press hard)
    "Hollowbox": ((0.0, 0.0, 0.03), np.eye(3)),
    # the disc's rim, pinched from the robot's side (−y): the hand tilted towards +y slides one
    # finger under the disc, the other over it. The disc (12 cm) is wider than the open fingers
    # (6.1 cm) and its rim (1.4 cm) about as thick as the closed fingers' gap; pinched, it turns
    # until it lies across the fingers (`HELD_TURN`) and is held nearly closed (`HELD_GAP`).
    # 40° did best on the four arms' no-obstacle PickPlace (35°-60° tried); from the goal's side
    # (+y) the wrist meets the shelf and the GoalWall (BENCHMARKS.md)
    "Plate": ((0.0, -0.035, 0.02), _turn(0, PLATE_TILT)),
    # the bar between the discs (which are wider than the open fingers), from the robot's side
    # with the hand tilted far enough for the fingers to pass under the top disc
    "Dumbbell": ((0.0, 0.0, -0.008), _turn(2, DUMBBELL_YAW) @ _turn(1, -DUMBBELL_TILT)),
}

# How an object turns in the fingers, from upright, once held: the pinched Plate turns until its
# disc lies along the fingers (measured: 50° at a 40° hand tilt), so it reaches further below
HELD_TURN: Final = {"Plate": _turn(0, PLATE_TILT - math.pi / 2)}


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation between two rotation matrices."""
    return math.acos(min(1.0, max(-1.0, (float(np.trace(a.T @ b)) - 1.0) / 2.0)))


def joint_action(
    jac: np.ndarray,
    rotation: np.ndarray,
    site: np.ndarray,
    target: np.ndarray,
    target_rotation: np.ndarray,
) -> np.ndarray:
    """The 7 arm actions that move the grip site (Jacobian `jac`, rotation matrix `rotation`)
    towards a position and a rotation."""
    step = POSITION_GAIN * (target - site)
    # height and travel are capped apart, so that a long travel does not drown a height error
    # (a held object's weight makes the arm sag)
    norm = math.hypot(step[0], step[1])
    if norm > MAX_STEP:
        step[:2] *= MAX_STEP / norm
    step[2] = min(max(step[2], -MAX_STEP), MAX_STEP)
    # orientation error: the axis part of the rotation from `rotation` to `target_rotation`
    e = target_rotation @ rotation.T
    turn = 0.5 * ROTATION_GAIN * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    # capped like the travel: an uncapped large turn would slow every other joint to a crawl
    # when the actions are scaled down together
    size = math.hypot(*turn)
    if size > MAX_TURN:
        turn *= MAX_TURN / size
    twist = np.concatenate([step, turn])
    dq = jac.T @ np.linalg.solve(jac @ jac.T + _DAMPING_6, twist)
    action = dq / JOINT_DELTA
    peak = float(np.abs(action).max())
    return action / peak if peak > 1.0 else action


class ScriptedExpert:
    """A batched scripted policy over a fixed list of tasks: `act(obs)` as a trained policy's.

    Args:
        tasks: the task of each env, in batch order (names, 4-sequences or Tasks).
        noise: standard deviation of Gaussian noise added to every action entry (then clipped
            to [-1, 1]); 0 gives the deterministic expert.
        seed: seed of the noise generator (`np.random.default_rng`).
    """

    def __init__(
        self,
        tasks: Sequence[str | Sequence[str | None] | Task],
        *,
        noise: float = 0.0,
        seed: int | None = None,
    ) -> None:
        if not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise >= 0):
            raise ScriptedError(f"noise must be a finite number >= 0, got {noise!r}")
        self.tasks = [Task.parse(t) for t in tasks]
        if not self.tasks:
            raise ScriptedError("ScriptedExpert needs at least one task")
        self.noise = float(noise)
        self._rng = np.random.default_rng(seed)
        self._scripts = [task_script(t) for t in self.tasks]

    def act(self, obs: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Actions (N, 8) in [-1, 1] for observations (N, 93) or (N, 77) of the tasks in order."""
        batch = np.asarray(obs, dtype=np.float64)
        dims = {observation_layout(True).dim: True, observation_layout(False).dim: False}
        if batch.ndim != 2 or batch.shape[0] != len(self.tasks) or batch.shape[1] not in dims:
            raise ScriptedError(
                f"observations have shape {batch.shape}; expected ({len(self.tasks)}, 93) "
                "or (n, 77), one row per task"
            )
        layout = observation_layout(dims[batch.shape[1]])
        actions = np.stack(
            [
                _act_one(script, row, layout.fields)
                for script, row in zip(self._scripts, batch, strict=True)
            ]
        )
        if self.noise > 0:
            actions = actions + self._rng.normal(0.0, self.noise, actions.shape)
        return np.clip(actions, -1.0, 1.0).astype(np.float32)

    __call__ = act


def _act_one(script: TaskScript, row: np.ndarray, fields: dict[str, slice]) -> np.ndarray:
    task = script.task
    obj = row[fields["obj_pos"]]
    site = row[fields["robot0_eef_pos"]]
    angles = np.arctan2(row[fields["robot0_joint_pos_sin"]], row[fields["robot0_joint_pos_cos"]])
    jac, site_rotation = site_jacobian(task.robot, angles)
    fingers = row[fields["robot0_gripper_qpos"]]
    finger, gap = float(fingers[0]), float(fingers[0] - fingers[1])
    finger_speed = abs(float(row[fields["robot0_gripper_qvel"]][0]))
    rotation = _quat_matrix(row[fields["obj_quat"]])
    grasp_tilt, carry_tilt = script.grasp_tilt_at(obj), script.carry_tilt
    if script.topple:
        bar = rotation[:, 2]
        if abs(bar[2]) > LYING and not script.done(obj):
            target = _topple_target(script, obj, rotation, site)
            return _action(jac, site_rotation, site, target, grasp_tilt, 1.0)
        across = _turn(2, across_bar(site_rotation, bar))
        grasp_point = obj + np.array(script.grasp)
        # the script's tilts are for a bar along y: turned to the bar as it lies
        grasp_tilt = grasp_tilt @ _turn(2, -TOPPLE_YAW) @ across
        carry_tilt = carry_tilt @ _turn(2, -TOPPLE_YAW) @ across
    else:
        grasp_point = obj + rotation @ np.array(script.grasp)
    error = grasp_point - site
    approach = grasp_tilt @ DOWN
    depth = float(error @ approach)
    lateral = math.hypot(*(error - depth * approach))
    at_depth = AT_DEPTH.get((task.object, task.objective), 0.012)
    at_grasp = lateral < AT_GRASP.get(task.object, 0.006) and abs(depth) < at_depth
    # the fingers stopped on something: short of closed (or, opening from inside, just off it)
    lowest = CLOSED_GAP + HELD_GAP.get(task.object, 0.004)
    something_held = lowest < gap < 2 * OPEN_FINGER - 0.008
    near = math.hypot(*error) < HELD_RADIUS.get(task.object, 0.025)
    lifted = obj[2] > script.rest_z + LIFTED
    holding = near and something_held and (finger_speed < 0.01 or lifted)

    take, tilt = script.take, grasp_tilt
    if script.done(obj):
        tilt = carry_tilt
        if script.release:
            target, grip = site + np.array([0.0, 0.0, 0.05]), -take
        else:
            target, grip = site, take
    elif holding:
        goal = script.carry_target(obj)
        target, grip = site + (goal - obj), take
        tilt = carry_tilt
        if script.release and math.dist(script.finish, obj) < 0.015:
            grip = -take
    elif at_grasp:
        target, grip = grasp_point, take
    else:
        grip = -take
        hover = grasp_point - HOVER * approach
        ready = finger > OPEN_FINGER - 0.001 if take > 0 else finger < EMPTY_FINGER + 0.001
        aligned = _angle(site_rotation, tilt @ SITE_ROTATION) < ALIGNED
        if ready and aligned and lateral < 0.02 and 0.0 < depth < HOVER + 0.01:
            # on the approach line, or near it: along it, straightening on the way
            target = grasp_point if lateral < 0.006 else grasp_point - depth * approach
        else:
            target = _route(script, site, hover, lateral)
    return _action(jac, site_rotation, site, target, tilt, grip)


def across_bar(site_rotation: np.ndarray, bar: np.ndarray) -> float:
    """The hand's turn about the vertical (from upright, radians) that closes the fingers across
    a lying bar (its axis `bar`): of the two, half a turn apart, the one nearer the hand's now
    (a turn of nearly half a turn is asked for at almost no speed)."""
    hand = site_rotation @ SITE_ROTATION.T
    hand_yaw = math.atan2(hand[1, 0], hand[0, 0])
    return hand_yaw + math.remainder(math.atan2(bar[1], bar[0]) - hand_yaw, math.pi)


def _action(
    jac: np.ndarray,
    site_rotation: np.ndarray,
    site: np.ndarray,
    target: np.ndarray,
    tilt: np.ndarray,
    grip: float,
) -> np.ndarray:
    action = np.zeros(ACTION_DIM)
    action[:7] = joint_action(jac, site_rotation, site, target, tilt @ SITE_ROTATION)
    action[7] = grip
    return action


def _route(script: TaskScript, site: np.ndarray, hover: np.ndarray, lateral: float) -> np.ndarray:
    """Towards `hover` (a point `lateral` away across): up first, and over an object wall."""
    target = hover.copy()
    if site[2] < hover[2] - 0.01 and lateral > 0.02:
        target = np.array([site[0], site[1], hover[2]])  # up first, then across
    if script.over_z is not None and site[0] < _wall_extent(script.task.obstacle)[0] + 0.04:
        # still on the robot's side of the wall: over its top first
        target[2] = max(target[2], script.over_z)
        if site[2] < script.over_z - 0.03:
            target[:2] = site[:2] + 0.2 * (target[:2] - site[:2])
    return target


def push_direction(robot: str) -> np.ndarray:
    """The direction (world, horizontal) in which `robot` pushes the upright Dumbbell over."""
    turn = PUSH_TURN.get(robot, 0.0)
    return np.array([math.sin(turn), math.cos(turn), 0.0])


def _topple_target(
    script: TaskScript, obj: np.ndarray, rotation: np.ndarray, site: np.ndarray
) -> np.ndarray:
    """Where the closed hand goes to push the upright Dumbbell over: beside its top disc, then
    along `push_direction`; once it is falling, up out of its way."""
    up = math.copysign(1.0, rotation[2, 2])  # the Dumbbell is the same either way up
    top = obj + rotation @ np.array([0.0, 0.0, up * DUMBBELL_TOP])
    push = push_direction(script.task.robot)
    height = PUSH_HEIGHTS.get((script.task.robot, script.task.obstacle), PUSH_HEIGHT)
    push_from = top - PUSH_BACK * push + np.array([0.0, 0.0, height])
    if abs(rotation[2, 2]) < UPRIGHT:
        return np.array([site[0], site[1], top[2] + HOVER])
    off = site - push_from
    along = float(off @ push)
    across = math.hypot(*(off[:2] - along * push[:2]))
    if across < PUSH_ACROSS and abs(off[2]) < 0.015 and -0.02 < along < PUSH_BACK + PUSH_TO:
        return push_from + (PUSH_BACK + PUSH_TO) * push
    lateral = math.hypot(off[0], off[1])
    if lateral < 0.01 and -0.01 < off[2] < HOVER + 0.01:
        return push_from  # down beside the disc
    return _route(script, site, push_from + np.array([0.0, 0.0, HOVER]), lateral)
