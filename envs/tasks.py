"""The task table: pure data. Tasks differ only in these numbers, never in code.

Objects start in four slots along the back of the table (x from left to right, `SLOT_XY`) and are
moved to four regions along the front (`REGION_XY`). A task names its target either by object
(``obj``) or by slot (``slot``, the spatial suite: the object is whichever one the episode's layout
puts there), a region, optionally a second (object or slot, region) stage (the long suite), a horizon
in decision steps, and its layout distribution: which object-to-slot assignments may be drawn and
how much slots, regions and yaw are jittered.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np

# numpy only: envs/make_instruction_embeddings.py loads this file on its own, without jax or mujoco.
NUM_OBJECTS = 4  # == len(envs.scene.OBJECTS), checked in envs.scene

SUITES = ("spatial", "object", "goal", "long")

SLOT_XY = np.array([[-0.21, 0.10], [-0.07, 0.10], [0.07, 0.10], [0.21, 0.10]], np.float32)
REGION_XY = np.array([[-0.21, -0.12], [-0.07, -0.12], [0.07, -0.12], [0.21, -0.12]], np.float32)
# Every assignment of the 4 objects to the 4 slots: PERMUTATIONS[k][i] = slot of object i.
PERMUTATIONS = np.array(list(itertools.permutations(range(NUM_OBJECTS))), np.int32)
IDENTITY = (0, 1, 2, 3)


@dataclasses.dataclass(frozen=True)
class Task:
    """One task. Indices refer to `envs.scene.OBJECTS`, `envs.scene.REGIONS` and `SLOT_XY`; -1 means unused."""

    name: str
    suite: str
    instruction: str
    obj: int = -1  # target object of stage 1, or -1 when it is chosen by `slot`
    slot: int = -1  # stage-1 target = the object placed in this slot (spatial suite)
    region: int = 0
    obj2: int = -1  # stage 2 (long suite); obj2 = slot2 = -1 for one-stage tasks
    slot2: int = -1
    region2: int = -1
    horizon: int = 50  # decision steps
    layouts: tuple[tuple[int, ...], ...] | None = None  # allowed object->slot maps; None = all 24
    slot_jitter: tuple[float, float] = (0.02, 0.035)  # uniform +-x, +-y around each slot (m)
    region_jitter: float = 0.012  # uniform +- around each region centre in x and y (m)
    yaw_range: float = 0.2  # object yaw uniform in +-yaw_range (rad)

    @property
    def num_stages(self) -> int:
        return 2 if (self.obj2 >= 0 or self.slot2 >= 0) else 1


_PLACE = {0: "on the red plate", 1: "on the green plate", 2: "on the blue plate", 3: "in the white tray"}
_WHAT = {0: "red cube", 1: "green box", 2: "blue block", 3: "yellow bar"}
_WHERE = {0: "on the far left", 1: "second from the left", 2: "second from the right", 3: "on the far right"}


_SLOT_NAME = ("far_left", "second_left", "second_right", "far_right")
_OBJ_NAME = ("red_cube", "green_box", "blue_block", "yellow_bar")
_REGION_NAME = ("red_plate", "green_plate", "blue_plate", "tray")


def _spatial(slot, region):
    text = f"pick up the object {_WHERE[slot]} and place it {_PLACE[region]}"
    name = f"{_SLOT_NAME[slot]}_to_{_REGION_NAME[region]}"
    return Task(name, "spatial", text, slot=slot, region=region, horizon=50)


def _object(obj, region):
    text = f"pick up the {_WHAT[obj]} and place it {_PLACE[region]}"
    return Task(f"{_OBJ_NAME[obj]}_to_{_REGION_NAME[region]}", "object", text, obj=obj, region=region, horizon=50)


def _goal(obj, region):
    text = f"put the {_WHAT[obj]} {_PLACE[region]}"
    return Task(f"{_OBJ_NAME[obj]}_to_{_REGION_NAME[region]}", "goal", text, obj=obj, region=region, horizon=50,
                layouts=(IDENTITY,), slot_jitter=(0.015, 0.025))


def _long(obj, region, obj2, region2):
    text = f"put the {_WHAT[obj]} {_PLACE[region]}, then put the {_WHAT[obj2]} {_PLACE[region2]}"
    name = f"{_OBJ_NAME[obj]}_{_REGION_NAME[region]}_then_{_OBJ_NAME[obj2]}_{_REGION_NAME[region2]}"
    return Task(name, "long", text, obj=obj, region=region, obj2=obj2, region2=region2, horizon=110)


# (slot or object, region[, second object, second region]) of each task; its name and instruction follow from them
TASKS: tuple[Task, ...] = (
    *(_spatial(slot, region) for slot, region in ((0, 0), (3, 1), (1, 2), (2, 3))),
    *(_object(obj, 3) for obj in range(4)),
    *(_goal(obj, region) for obj, region in ((0, 2), (1, 0), (2, 3), (3, 1))),
    *(_long(*stages) for stages in ((0, 0, 1, 3), (2, 1, 3, 2), (1, 2, 0, 3), (3, 0, 2, 3))),
)
NUM_TASKS = len(TASKS)


def task_ids(suite: str) -> tuple[int, ...]:
    """Global indices (into `TASKS`) of a suite's tasks."""
    return tuple(i for i, t in enumerate(TASKS) if t.suite == suite)


def suite_horizon(suite: str) -> int:
    """The longest horizon (decision steps) of a suite's tasks."""
    return max(t.horizon for t in TASKS if t.suite == suite)


def full_name(task: Task) -> str:
    return f"{task.suite}/{task.name}"


@dataclasses.dataclass(frozen=True)
class TaskTable:
    """`TASKS` as arrays indexed by global task id (numpy; closed over as constants under jit)."""

    target_obj: np.ndarray  # [T, 2] int32, -1 = chosen by slot or stage absent
    target_slot: np.ndarray  # [T, 2] int32
    target_region: np.ndarray  # [T, 2] int32, -1 = stage absent
    horizon: np.ndarray  # [T] int32
    layout_logits: np.ndarray  # [T, 24] float32, 0 for allowed object->slot maps, -inf otherwise
    slot_jitter: np.ndarray  # [T, 2] float32
    region_jitter: np.ndarray  # [T] float32
    yaw_range: np.ndarray  # [T] float32

    def __hash__(self):
        return id(self)

    def __eq__(self, other):
        return self is other

    def row(self, task_id) -> dict:
        """The arrays of one task (task_id may be traced) -> dict of jax arrays."""
        import jax.numpy as jnp  # local: this module stays importable with numpy alone

        return {f.name: jnp.asarray(getattr(self, f.name))[task_id] for f in dataclasses.fields(self)}


def _layout_logits(task: Task) -> np.ndarray:
    if task.layouts is None:
        return np.zeros(len(PERMUTATIONS), np.float32)
    allowed = {tuple(p) for p in task.layouts}
    return np.array([0.0 if tuple(p) in allowed else -np.inf for p in PERMUTATIONS], np.float32)


def build_table(tasks: tuple[Task, ...] = TASKS, horizon: int | None = None) -> TaskTable:
    """Stacks the task list into arrays; `horizon` (if given) overrides every task's horizon."""
    i32 = lambda x: np.asarray(x, np.int32)
    f32 = lambda x: np.asarray(x, np.float32)
    return TaskTable(
        target_obj=i32([[t.obj, t.obj2] for t in tasks]),
        target_slot=i32([[t.slot, t.slot2] for t in tasks]),
        target_region=i32([[t.region, t.region2] for t in tasks]),
        horizon=i32([horizon if horizon is not None else t.horizon for t in tasks]),
        layout_logits=np.stack([_layout_logits(t) for t in tasks]),
        slot_jitter=f32([t.slot_jitter for t in tasks]),
        region_jitter=f32([t.region_jitter for t in tasks]),
        yaw_range=f32([t.yaw_range for t in tasks]),
    )
