"""The physical success check: object centre inside the region, object resting on the table,
gripper open; a two-stage task needs both of its sub-goals to hold at the same time."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import scene

REST_LIN_VEL = 0.03  # m/s: an object slower than this (and REST_ANG_VEL) is resting
REST_ANG_VEL = 0.5  # rad/s
ON_TABLE_TOL = 0.006  # m: the object's lowest corner is at most this high -> it stands on the table


def quat_to_mat(quat: jax.Array) -> jax.Array:
    """Rotation matrices [..., 3, 3] of unit quaternions (w, x, y, z) [..., 4]."""
    w, x, y, z = jnp.moveaxis(quat, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def lowest_corner_z(pos: jax.Array, quat: jax.Array, half: jax.Array) -> jax.Array:
    """Height of each box's lowest corner: pos [N, 3], quat [N, 4], half extents [N, 3] -> [N]."""
    rz = quat_to_mat(quat)[..., 2, :]  # world-z components of the box axes
    return pos[..., 2] - jnp.sum(jnp.abs(rz) * half, axis=-1)


def objects_resting(data, half_sizes) -> jax.Array:
    """[NUM_OBJECTS] bool: on the table (lowest corner near z = 0) and nearly still."""
    lin, ang = scene.object_vel(data)
    low = lowest_corner_z(scene.object_pos(data), scene.object_quat(data), jnp.asarray(half_sizes))
    still = (jnp.linalg.norm(lin, axis=-1) < REST_LIN_VEL) & (jnp.linalg.norm(ang, axis=-1) < REST_ANG_VEL)
    return (low < ON_TABLE_TOL) & still


def objects_in_regions(data) -> jax.Array:
    """[NUM_OBJECTS, NUM_REGIONS] bool: object centre within REGION_RADIUS (xy) of the region centre."""
    d = scene.object_pos(data)[:, None, :2] - scene.region_pos(data)[None, :, :2]
    return jnp.linalg.norm(d, axis=-1) < scene.REGION_RADIUS


def gripper_open(data) -> jax.Array:
    """Both fingers (nearly) fully open."""
    return jnp.all(scene.finger_closure(data) < scene.FINGER_OPEN_MAX)


def subgoals_met(data, target_obj, target_region, half_sizes) -> jax.Array:
    """[2] bool per stage: its object rests inside its region (an absent stage, index -1, counts as met)."""
    placed = objects_in_regions(data) & objects_resting(data, half_sizes)[:, None]
    obj = jnp.maximum(target_obj, 0)
    reg = jnp.maximum(target_region, 0)
    return jnp.where(target_obj >= 0, placed[obj, reg], True)


def is_success(data, target_obj, target_region, half_sizes) -> jax.Array:
    """The task's physical success check (bool scalar); target_obj/target_region are [2] int32."""
    return jnp.all(subgoals_met(data, target_obj, target_region, half_sizes)) & gripper_open(data)
