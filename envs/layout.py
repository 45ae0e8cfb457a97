"""Per-episode initial layouts, drawn from the reset key and the task's layout distribution."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene, tasks

GRIPPER_START = np.array([0.0, 0.0, 0.18], np.float32)
GRIPPER_START_JITTER = np.array([0.05, 0.04, 0.02], np.float32)


def _uniform(key, shape, half_range):
    return jax.random.uniform(key, shape, jnp.float32, -1.0, 1.0) * half_range


def resolve_targets(row: dict, perm) -> tuple[jax.Array, jax.Array]:
    """Per-stage target objects and regions ([2] int32 each) of a task row under an object->slot map."""
    obj_in_slot = jnp.argsort(perm)
    by_slot = jnp.where(row["target_slot"] >= 0, obj_in_slot[jnp.maximum(row["target_slot"], 0)], -1)
    target_obj = jnp.where(row["target_obj"] >= 0, row["target_obj"], by_slot)
    return target_obj.astype(jnp.int32), row["target_region"].astype(jnp.int32)


def sample_layout(key, table: tasks.TaskTable, task_id, half_sizes: np.ndarray):
    """Draws one layout. Returns a dict: gripper [3], obj_pos [4, 3], obj_quat [4, 4],
    region_pos [4, 3], perm [4] (slot of each object), target_obj [2], target_region [2]."""
    row = table.row(task_id)
    k_perm, k_slot, k_yaw, k_reg, k_grip = jax.random.split(key, 5)
    perm = jnp.asarray(tasks.PERMUTATIONS)[jax.random.categorical(k_perm, row["layout_logits"])]
    xy = jnp.asarray(tasks.SLOT_XY)[perm] + _uniform(k_slot, (scene.NUM_OBJECTS, 2), row["slot_jitter"])
    obj_pos = jnp.concatenate([xy, jnp.asarray(half_sizes[:, 2:3])], axis=-1)
    yaw = _uniform(k_yaw, (scene.NUM_OBJECTS,), row["yaw_range"])
    reg_xy = jnp.asarray(tasks.REGION_XY) + _uniform(k_reg, (scene.NUM_REGIONS, 2), row["region_jitter"])
    region_pos = jnp.concatenate([reg_xy, jnp.full((scene.NUM_REGIONS, 1), scene.REGION_Z)], axis=-1)
    gripper = jnp.asarray(GRIPPER_START) + _uniform(k_grip, (3,), jnp.asarray(GRIPPER_START_JITTER))
    target_obj, target_region = resolve_targets(row, perm)
    return dict(gripper=gripper, obj_pos=obj_pos, obj_quat=scene.yaw_quat(yaw), region_pos=region_pos,
                perm=perm.astype(jnp.int32), target_obj=target_obj, target_region=target_region)
