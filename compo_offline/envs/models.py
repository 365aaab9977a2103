"""The MJCF of the task elements: objects, their goal markers, obstacles and the four arenas.

Dimensions follow composuite.md §1 (sizes are MuJoCo half-sizes). Each element is written as an
MJCF string here and compiled, together with robosuite's own robot, gripper and mount models, by
`compile_task` — the one place the model is assembled (robosuite's composition model: arena +
robot + objects → task).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from compo_offline.io import atomic_write_text
from compo_offline.tasks import Task

_TABLE_FRICTION: Final = "1 0.005 0.0001"
_OBSTACLE_RGBA: Final = "1 0.3 0.3 1"
_GOAL_RGBA: Final = "0.8 0.8 0.8 0.3"

# Table 1 (object start) and the objective-dependent table 2 (goal), composuite.md §1.4.
BIN1_POS: Final = (0.1, -0.26, 0.8)
BIN1_HALF: Final = (0.2, 0.25, 0.02)
BIN2_HALF: Final = (0.2, 0.175, 0.02)
BIN2_POS: Final = {
    "PickPlace": (0.1, 0.18, 0.8),
    "Push": (0.1, 0.13, 0.8),
    "Shelf": (0.1, 0.18, 0.8),
    "Trashcan": (0.1, 0.18, 0.8),
}
SHELF_POS: Final = (0.1, 0.33, 0.8)
ARENA_MEMORY: Final = "16M"  # MuJoCo's per-MjData arena for contacts and constraints
TRASHCAN_POS: Final = (0.1, 0.18, 0.825)
# The MuJoCo release whose contacts are the original benchmark's (2.3.7's): box-box depths as
# 2.3.7 computed them; 3.9 reports twice the overlap, so grasps and drops differ (README).
ORIGINAL_CONTACTS_MUJOCO: Final = "3.3.7"
# Hand bodies whose place in their last link robosuite 1.5 changed (spec §8.8): the original
# benchmark's value, so that grip site, grasps and the published data's geometry agree.
ORIGINAL_HAND_POS: Final = {"Kinova3": "0 0 -0.065"}  # robosuite 1.5: "0 0 -0.0615"


@dataclass(frozen=True)
class Geom:
    """A box or cylinder of an element (local frame of the element body)."""

    kind: str  # "box" | "cylinder"
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: str = "1 1 1"


@dataclass(frozen=True)
class ElementShape:
    """Geometry and contact parameters of an object, goal marker or obstacle."""

    geoms: tuple[Geom, ...]
    bottom: float  # z of bottom_site
    top: float  # z of top_site
    horizontal_radius: float  # x of horizontal_radius_site (robosuite reads x only)
    contact: str = ""  # extra geom attributes (condim, solref, solimp)
    material_geoms: tuple[Geom, ...] = ()  # non-colliding group-0 twins that add 1 g each


_SOFT = 'condim="4" solref="0.001 1" solimp="0.99 0.99 0.01"'

OBJECTS: Final[dict[str, ElementShape]] = {
    "Box": ElementShape(
        geoms=(Geom("box", (0.02, 0.02, 0.03)),),
        material_geoms=(Geom("box", (0.02, 0.02, 0.03)),),
        bottom=-0.03,
        top=0.03,
        horizontal_radius=0.02,
    ),
    "Dumbbell": ElementShape(
        geoms=(
            Geom("cylinder", (0.02, 0.045)),
            Geom("cylinder", (0.045, 0.0035), (0, 0, 0.045)),
            Geom("cylinder", (0.045, 0.0035), (0, 0, -0.045)),
        ),
        material_geoms=(
            Geom("cylinder", (0.02, 0.045)),
            Geom("cylinder", (0.045, 0.0035), (0, 0, 0.045)),
            Geom("cylinder", (0.045, 0.0035), (0, 0, -0.045)),
        ),
        bottom=-0.052,
        top=0.052,
        horizontal_radius=0.045,
        contact=_SOFT,
    ),
    "Plate": ElementShape(
        geoms=(
            Geom("box", (0.01, 0.01, 0.02), friction=_TABLE_FRICTION),
            Geom("cylinder", (0.06, 0.007), (0, 0, 0.02)),
        ),
        material_geoms=(
            Geom("box", (0.01, 0.01, 0.02)),
            Geom("cylinder", (0.06, 0.007), (0, 0, 0.02)),
        ),
        bottom=-0.02,
        top=0.034,
        horizontal_radius=0.06,
        contact=_SOFT,
    ),
    "Hollowbox": ElementShape(
        geoms=(
            Geom("box", (0.03, 0.03, 0.008)),
            Geom("box", (0.03, 0.008, 0.03), (0, 0.03, 0.03)),
            Geom("box", (0.03, 0.008, 0.03), (0, -0.03, 0.03)),
            Geom("box", (0.008, 0.03, 0.03), (0.03, 0, 0.03)),
            Geom("box", (0.008, 0.03, 0.03), (-0.03, 0, 0.03)),
        ),
        material_geoms=(
            Geom("box", (0.03, 0.008, 0.03), (0, 0.03, 0.03)),
            Geom("box", (0.03, 0.008, 0.03), (0, -0.03, 0.03)),
            Geom("box", (0.008, 0.03, 0.03), (0.03, 0, 0.03)),
            Geom("box", (0.008, 0.03, 0.03), (-0.03, 0, 0.03)),
        ),
        bottom=-0.008,
        top=0.068,
        horizontal_radius=0.038,
    ),
}

# Goal markers: the same shapes except the wider Dumbbell discs and the thinner Plate; the sites
# are those of the dynamic object, so the goal height uses the same bottom offset.
GOAL_MARKERS: Final[dict[str, ElementShape]] = {
    "Box": OBJECTS["Box"],
    "Dumbbell": ElementShape(
        geoms=(
            Geom("cylinder", (0.02, 0.045)),
            Geom("cylinder", (0.05, 0.0035), (0, 0, 0.045)),
            Geom("cylinder", (0.05, 0.0035), (0, 0, -0.045)),
        ),
        bottom=-0.052,
        top=0.052,
        horizontal_radius=0.05,
    ),
    "Plate": ElementShape(
        geoms=(Geom("box", (0.01, 0.01, 0.016)), Geom("cylinder", (0.06, 0.005), (0, 0, 0.016))),
        bottom=-0.02,
        top=0.034,
        horizontal_radius=0.06,
    ),
    "Hollowbox": OBJECTS["Hollowbox"],
}

OBSTACLES: Final[dict[str, ElementShape]] = {
    "ObjectWall": ElementShape(
        geoms=(Geom("box", (0.1, 0.005, 0.125), (0, 0, 0.02)),),
        bottom=-0.125,
        top=0.125,
        horizontal_radius=0.1,
    ),
    "ObjectDoor": ElementShape(
        geoms=(
            Geom("box", (0.07, 0.005, 0.125), (-0.16, 0, 0.02)),
            Geom("box", (0.07, 0.005, 0.125), (0.16, 0, 0.02)),
        ),
        bottom=-0.125,
        top=0.125,
        horizontal_radius=0.07,
    ),
    "GoalWall": ElementShape(
        geoms=(Geom("box", (0.105, 0.005, 0.14), (-0.095, 0, 0.02)),),
        bottom=-0.14,
        top=0.14,
        horizontal_radius=0.08,
    ),
}

# Fixed obstacle poses (world position, wxyz quaternion): composuite.md §1.3.
_QUARTER_TURN: Final = (0.7071067811865476, 0.0, 0.0, 0.7071067811865476)
OBSTACLE_POSES: Final = {
    "ObjectWall": (
        (BIN1_POS[0] - BIN1_HALF[0] / 2.2, BIN1_POS[1], BIN1_POS[2] + 0.125),
        _QUARTER_TURN,
    ),
    "ObjectDoor": (
        (BIN1_POS[0] - BIN1_HALF[0] / 2.2, BIN1_POS[1], BIN1_POS[2] + 0.125),
        _QUARTER_TURN,
    ),
    "GoalWall": (
        (BIN1_POS[0], BIN1_POS[1] + BIN1_HALF[1], BIN1_POS[2] + 0.14),
        (1.0, 0.0, 0.0, 0.0),
    ),
}


def goal_position(task: Task) -> tuple[float, float, float]:
    """World position of the goal marker of `task` (fixed per task; composuite.md §1.4)."""
    rest = -OBJECTS[task.object].bottom  # the marker's bottom sits on the reference height
    if task.objective == "Shelf":
        return (SHELF_POS[0], SHELF_POS[1] - 0.1, SHELF_POS[2] + 0.145 + rest)
    if task.objective == "Trashcan":
        return (TRASHCAN_POS[0], TRASHCAN_POS[1], TRASHCAN_POS[2] + 0.005 + rest)
    x, y, z = BIN2_POS[task.objective]
    return (x, y, z + rest)


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:g}" for v in values)


def _geom_xml(geom: Geom, attrs: str) -> str:
    return f'<geom type="{geom.kind}" size="{_fmt(geom.size)}" pos="{_fmt(geom.pos)}" {attrs}/>'


def element_xml(name: str, shape: ElementShape, role: str) -> str:
    """MJCF of one element for robosuite's MujocoXMLObject; role: object, goal or obstacle."""
    if role == "object":
        geoms = [
            _geom_xml(g, f'group="0" friction="{g.friction}" {shape.contact}') for g in shape.geoms
        ]
        geoms += [
            _geom_xml(g, f'group="0" contype="0" conaffinity="0" mass="0.001" {shape.contact}')
            for g in shape.material_geoms
        ]
    elif role == "goal":
        attrs = f'group="1" contype="0" conaffinity="0" mass="0.0001" rgba="{_GOAL_RGBA}"'
        geoms = [_geom_xml(g, attrs) for g in shape.geoms]
    else:
        attrs = f'group="0" mass="1000" rgba="{_OBSTACLE_RGBA}" friction="{_TABLE_FRICTION}"'
        geoms = [_geom_xml(g, attrs) for g in shape.geoms]
    hr = shape.horizontal_radius
    return f"""<mujoco model="{name}">
  <worldbody>
    <body>
      <body name="object">
        {chr(10).join(geoms)}
      </body>
      <site name="bottom_site" pos="0 0 {shape.bottom:g}" size="0.002" rgba="0 0 0 0"/>
      <site name="top_site" pos="0 0 {shape.top:g}" size="0.002" rgba="0 0 0 0"/>
      <site name="horizontal_radius_site" pos="{hr:g} {hr:g} 0" size="0.002" rgba="0 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


_VISUAL_TWIN = 'contype="0" conaffinity="0" rgba="0.65 0.5 0.35 1"'


def _box(
    name: str, pos: tuple[float, ...], half: tuple[float, ...], twin: str = _VISUAL_TWIN
) -> str:
    """A colliding box plus its group-1 twin (robosuite's convention) with `twin` attributes."""
    p, s = _fmt(pos), _fmt(half)
    return (
        f'<geom name="{name}" type="box" pos="{p}" size="{s}" group="0" '
        f'friction="{_TABLE_FRICTION}" rgba="0.5 0.35 0.2 1"/>\n'
        f'<geom name="{name}_visual" type="box" pos="{p}" size="{s}" group="1" {twin}/>'
    )


def _table1(objective: str) -> str:
    hx, hy, _ = BIN1_HALF
    parts = [_box("floor1", (0, 0, 0), BIN1_HALF)]
    rims = {
        "rim1_py": ((0, hy, 0.03), (hx + 0.01, 0.01, 0.01)),
        "rim1_my": ((0, -hy, 0.03), (hx + 0.01, 0.01, 0.01)),
        "rim1_px": ((hx, 0, 0.03), (0.01, hy, 0.01)),
        "rim1_mx": ((-hx, 0, 0.03), (0.01, hy, 0.01)),
    }
    if objective == "Push":
        del rims["rim1_py"]  # open towards table 2: one continuous surface
    parts += [_box(name, pos, half) for name, (pos, half) in rims.items()]
    return f'<body name="bin1" pos="{_fmt(BIN1_POS)}">\n' + "\n".join(parts) + "\n</body>"


def _table2(objective: str) -> str:
    hx, hy, _ = BIN2_HALF
    parts = [_box("floor2", (0, 0, 0), BIN2_HALF)]
    walls = {
        "wall2_py": ((0, hy, 0.05), (hx, 0.01, 0.05)),
        "wall2_my": ((0, -hy, 0.05), (hx + 0.01, 0.01, 0.05)),
        "wall2_px": ((hx, 0, 0.05), (0.01, hy, 0.05)),
        "wall2_mx": ((-hx, 0, 0.05), (0.01, hy, 0.05)),
    }
    if objective == "Push":
        del walls["wall2_my"]
    parts += [_box(name, pos, half) for name, (pos, half) in walls.items()]
    pos = _fmt(BIN2_POS[objective])
    return f'<body name="bin2" pos="{pos}">\n' + "\n".join(parts) + "\n</body>"


def _shelf() -> str:
    # The twins of the bottom and top blocks collide with the object too (conaffinity 1), as in
    # the original XML.
    collide = 'contype="0" conaffinity="1" rgba="0.6 0.45 0.3 1"'
    parts = [
        _box("shelf_collision", (0, 0, 0.15), (0.2, 0.01, 0.15)),
        _box("shelf_bottom_collision", (0, -0.09, 0.0725), (0.2, 0.1, 0.0725), collide),
        _box("shelf_top_collision", (0, -0.09, 0.35), (0.2, 0.1, 0.05), collide),
    ]
    return f'<body name="shelf" pos="{_fmt(SHELF_POS)}">\n' + "\n".join(parts) + "\n</body>"


def _trashcan() -> str:
    blue = 'contype="0" conaffinity="0" rgba="0.1 0.1 0.5 0.5"'
    parts = [
        _box("trashcan5_collision", (0, 0, 0), (0.08, 0.08, 0.005), blue),
        _box("trashcan1_collision", (0, 0.08, 0.0805), (0.08, 0.005, 0.08), blue),
        _box("trashcan2_collision", (0, -0.08, 0.0805), (0.08, 0.005, 0.08), blue),
        _box("trashcan3_collision", (0.08, 0, 0.0805), (0.005, 0.08, 0.08), blue),
        _box("trashcan4_collision", (-0.08, 0, 0.0805), (0.005, 0.08, 0.08), blue),
    ]
    return f'<body name="trashcan" pos="{_fmt(TRASHCAN_POS)}">\n' + "\n".join(parts) + "\n</body>"


def arena_xml(objective: str) -> str:
    """MJCF of the arena of `objective`: floor, both tables, fixtures, lights and cameras."""
    fixture = {"Shelf": _shelf(), "Trashcan": _trashcan()}.get(objective, "")
    return f"""<mujoco model="{objective.lower()}_arena">
  <asset>
    <texture name="texplane" type="2d" builtin="checker" rgb1="0.8 0.8 0.8" rgb2="0.7 0.7 0.7"
             width="512" height="512"/>
    <material name="floorplane" texture="texplane" texrepeat="4 4" texuniform="true"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 0" size="3 3 0.125" condim="3" group="1"
          material="floorplane"/>
    <light pos="1 1 4" dir="-0.2 -0.2 -1" directional="true" diffuse="0.6 0.6 0.6"/>
    <light pos="-3 -3 3" dir="0.5 0.5 -0.5" diffuse="0.3 0.3 0.3"/>
    <camera mode="fixed" name="frontview" pos="1.6 0 1.45" quat="0.56 0.43 0.43 0.56"/>
    <camera mode="fixed" name="birdview" pos="-0.2 0 3.0" quat="0.7071 0 0 0.7071"/>
    <camera mode="fixed" name="agentview" pos="0.5 0 1.35" quat="0.653 0.271 0.271 0.653"/>
    <camera mode="fixed" name="sideview" pos="-0.0565 1.2761 1.4880"
            quat="0.0099 0.0069 0.5912 0.8064"/>
    {_table1(objective)}
    {_table2(objective)}
    {fixture}
  </worldbody>
</mujoco>
"""


def _return_freed_memory() -> None:
    """Hand the compiler's freed heap back to the OS (glibc keeps it: ~26 MB per env built)."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to do
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def _xml_file(name: str, text: str) -> str:
    """A file holding `text` for robosuite's MJCF parser, which reads files only.

    Files are named by content in one folder per user, so processes share them and nothing
    accumulates; each is written atomically.
    """
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / f"compo-offline-mjcf-{os.getuid()}"
    path = folder / f"{name}-{digest}.xml"
    if not path.exists():
        atomic_write_text(path, text)
    return str(path)


@functools.cache
def warn_if_other_mujoco(version: str) -> None:
    """One line on stderr, once per process, when MuJoCo is not the release the project pins."""
    if version != ORIGINAL_CONTACTS_MUJOCO:
        print(
            f"warning: MuJoCo {version} is installed, not {ORIGINAL_CONTACTS_MUJOCO}: "
            "contacts differ from the original benchmark's (grasps, carries and drops of the "
            f"published data); pip install mujoco=={ORIGINAL_CONTACTS_MUJOCO}",
            file=sys.stderr,
            flush=True,
        )


# robosuite's import-time notes about what this project does not use (a private macro file, the
# robosuite_models robots, the mink IK of GR1): five lines in every process that builds an env.
_ROBOSUITE_LOGGER: Final = "robosuite_logs"
_ROBOSUITE_STARTUP_NOTES: Final = (
    "No private macro file found!",
    "It is recommended to use a private macro file",
    "To setup, run: python ",
    "Could not import robosuite_models.",
    "Could not load the mink-based whole-body IK.",
)


class _RobosuiteStartupNotes(logging.Filter):
    """Drops exactly robosuite's start-up notes; its other warnings pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_ROBOSUITE_STARTUP_NOTES)


def quiet_robosuite_startup() -> None:
    """Silence robosuite's start-up notes in this process (before robosuite is first imported)."""
    logger = logging.getLogger(_ROBOSUITE_LOGGER)
    if not any(isinstance(f, _RobosuiteStartupNotes) for f in logger.filters):
        logger.addFilter(_RobosuiteStartupNotes())


def compile_task(task: Task) -> tuple[Any, dict[str, Any]]:
    """Assemble and compile the MuJoCo model of `task`.

    Returns the `mujoco.MjModel` and the robosuite model parts whose names the env looks up
    (robot, gripper, object, goal marker, obstacle or None).
    """
    quiet_robosuite_startup()
    import mujoco
    from robosuite.models.arenas import Arena
    from robosuite.models.bases import robot_base_factory
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.objects import MujocoXMLObject
    from robosuite.models.robots import create_robot
    from robosuite.models.tasks import ManipulationTask

    warn_if_other_mujoco(mujoco.__version__)
    robot = create_robot(task.robot, idn=0)
    if task.robot in ORIGINAL_HAND_POS:
        hand = robot.worldbody.find(f".//body[@name='{robot.eef_name['right']}']")
        hand.set("pos", ORIGINAL_HAND_POS[task.robot])
    robot.add_base(base=robot_base_factory("RethinkMount", idn=0))
    gripper = gripper_factory("RethinkGripper", idn="0_right")
    robot.add_gripper(gripper, robot.eef_name["right"])
    robot.set_base_xpos(robot.base_xpos_offset["bins"])

    arena = Arena(_xml_file(f"arena_{task.objective}", arena_xml(task.objective)))
    arena.set_origin([0, 0, 0])
    obj = MujocoXMLObject(
        _xml_file(
            f"object_{task.object}", element_xml(task.object, OBJECTS[task.object], "object")
        ),
        name=task.object,
        joints=[{"type": "free", "damping": "0.0005"}],
        obj_type="all",
        duplicate_collision_geoms=True,
    )
    goal = MujocoXMLObject(
        _xml_file(
            f"goal_{task.object}", element_xml(task.object, GOAL_MARKERS[task.object], "goal")
        ),
        name=f"Visual{task.object.title()}",
        joints=None,
        obj_type="visual",
        duplicate_collision_geoms=True,
    )
    parts: list[Any] = [obj, goal]
    obstacle = None
    if task.obstacle != "None":
        shape = OBSTACLES[task.obstacle]
        obstacle = MujocoXMLObject(
            _xml_file(f"obstacle_{task.obstacle}", element_xml(task.obstacle, shape, "obstacle")),
            name=f"Obstacle{task.obstacle}",
            joints=None,
            obj_type="all",
            duplicate_collision_geoms=True,
        )
        parts.append(obstacle)
    model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=parts)
    # robosuite's nconmax/njmax of 5000 reserve a 1.3 GB arena per MjData; these scenes need a
    # few hundred contacts and constraint rows at most
    model.root.find("size").attrib = {"memory": ARENA_MEMORY}
    mj_model = model.get_model(mode="mujoco")
    # Convex pairs without a dedicated collider (the gripper's cylinder base against the shelf or
    # a wall) go through libccd, as in MuJoCo 2.3.7: 3.3's native CCD, its default, places those
    # contacts differently (a replayed Kinova3 shelf grasp drifts 0.4 mm with it, 1e-7 m without).
    mj_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    _return_freed_memory()
    return mj_model, {
        "robot": robot,
        "gripper": gripper,
        "object": obj,
        "goal": goal,
        "obstacle": obstacle,
    }
