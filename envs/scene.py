"""The tabletop scene: the MJCF model, its index layout, and pure accessors on MJX data.

One model serves every task and suite (constant shapes, so one compile of the physics step serves
them all). The accessors below read positions straight from ``qpos``/``qvel``/``mocap_pos``, so they
are valid right after a reset, before any physics step has filled the derived quantities.
"""
from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets")
SCENE_XML = os.path.join(ASSET_DIR, "tabletop.xml")

OBJECTS = ("red_cube", "green_box", "blue_block", "yellow_bar")
REGIONS = ("red_plate", "green_plate", "blue_plate", "white_tray")
NUM_OBJECTS = len(OBJECTS)
NUM_REGIONS = len(REGIONS)

# Index layout of the model (asserted against the compiled model in `load_model`).
GRIPPER_QPOS = slice(0, 3)  # carriage x, y, z == grasp point (finger centres) in world coordinates
FINGER_QPOS = slice(3, 5)  # finger closures, 0 = open, FINGER_MAX = fully closed
OBJECT_QPOS0 = 5  # first free joint; object i occupies qpos[5 + 7i : 12 + 7i]
OBJECT_QVEL0 = 5  # object i occupies qvel[5 + 6i : 11 + 6i]
CTRL_DIM = 4  # env control per control step: dx, dy, dz, grip (all in [-1, 1])
MOVE_SCALE = 0.015  # m of servo-target motion per control step at |d| = 1
MAX_LEAD = 0.04  # m: the servo target stays within this distance of the gripper (per axis)

FINGER_MAX = 0.05  # finger joint range [0, FINGER_MAX] (m)
FINGER_OPEN_MAX = 0.006  # both fingers below this closure count as "gripper open"
REGION_RADIUS = 0.04  # object centre within this xy distance of a region centre is "in" it
WORKSPACE_LO = np.array([-0.35, -0.3, 0.03], np.float32)
WORKSPACE_HI = np.array([0.35, 0.3, 0.35], np.float32)
REGION_Z = 0.0008


IMPLS = ("jax", "warp")  # MJX backends the envs run on; "warp" needs warp-lang (the project's [warp] extra)


@dataclasses.dataclass(frozen=True)
class SceneModel:
    """The compiled scene: the host MjModel, its MJX copy for backend ``impl``, and static per-object data."""

    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    object_half_sizes: np.ndarray  # [NUM_OBJECTS, 3] box half extents (m)
    impl: str = "jax"

    def __hash__(self):  # identity hash: the model is static, frozen data
        return id(self)

    def __eq__(self, other):
        return self is other


def _check_layout(m: mujoco.MjModel) -> None:
    names = [m.joint(i).name for i in range(m.njnt)]
    assert names[:5] == ["gx", "gy", "gz", "finger_l", "finger_r"], names
    for i, obj in enumerate(OBJECTS):
        j = m.joint(obj)
        assert int(m.jnt_qposadr[j.id]) == OBJECT_QPOS0 + 7 * i, obj
        assert int(m.jnt_dofadr[j.id]) == OBJECT_QVEL0 + 6 * i, obj
    for i, reg in enumerate(REGIONS):
        assert int(m.body_mocapid[m.body(reg).id]) == i, reg
    assert m.nu == 5 and m.nmocap == NUM_REGIONS
    from envs import tasks
    assert tasks.NUM_OBJECTS == NUM_OBJECTS


@functools.lru_cache(maxsize=None)
def load_model(xml_path: str = SCENE_XML, impl: str = "jax") -> SceneModel:
    """Loads and checks the scene once per process and backend; returns the cached `SceneModel`."""
    if impl not in IMPLS:
        raise ValueError(f"unknown MJX backend {impl!r}; valid: {', '.join(IMPLS)}")
    if impl == "warp" and (why := warp_missing()):
        raise ImportError(f"the Warp backend cannot run here: {why}")
    m = mujoco.MjModel.from_xml_path(xml_path)
    _check_layout(m)
    half = np.stack([m.geom_size[m.geom(obj).id] for obj in OBJECTS]).astype(np.float32)
    return SceneModel(mj_model=m, mjx_model=_put_model(m, impl), object_half_sizes=half, impl=impl)


def _put_model(m: mujoco.MjModel, impl: str) -> mjx.Model:
    model = mjx.put_model(m, impl=impl)
    if impl == "warp":  # the solver's iteration cap is a speed budget here (both backends stop there); without this,
        # Warp's kernels printf a warning for every world that reaches it
        model = model.replace(opt=model.opt.replace(_impl=model.opt._impl.replace(warn_overflow=0)))
    return model


def warp_missing() -> str | None:
    """None when MJX can step on its Warp backend here, else why not."""
    try:
        import warp  # noqa: F401
    except Exception as e:  # ImportError, or a RuntimeError from a broken CUDA set-up
        return f"warp-lang is not importable ({type(e).__name__}: {e}); pip install -e '.[warp]'"
    return None


def make_data(model: SceneModel, num_worlds: int | None = None):
    """One world's blank ``mjx.Data`` for ``model``'s backend (a template the env's reset fills in).

    Warp allocates contacts for all worlds together and constraints per world, up to fixed budgets; they are
    what the JAX backend allocates for this scene (its contact count per world x ``num_worlds``, its constraint
    count), so Warp never drops a contact or a constraint the JAX backend would keep."""
    if model.impl == "jax":
        return mjx.make_data(model.mjx_model)
    if not num_worlds:
        raise ValueError("the Warp backend needs num_worlds (the number of batched envs) to size its contact budget")
    jax_data = mjx.make_data(model.mj_model, impl="jax")
    ncon, nefc = int(jax_data._impl.contact.dist.shape[0]), int(jax_data._impl.efc_J.shape[0])
    return mjx.make_data(model.mj_model, impl="warp", naconmax=ncon * num_worlds, njmax=nefc)


def gripper_pos(data) -> jax.Array:
    """Grasp point (finger centres) in world coordinates, [3]."""
    return data.qpos[GRIPPER_QPOS]


def finger_closure(data) -> jax.Array:
    """Closure of the two fingers (0 open .. FINGER_MAX closed), [2]."""
    return data.qpos[FINGER_QPOS]


def object_pos(data) -> jax.Array:
    """Object centres, [NUM_OBJECTS, 3]."""
    q = data.qpos[OBJECT_QPOS0:OBJECT_QPOS0 + 7 * NUM_OBJECTS].reshape(NUM_OBJECTS, 7)
    return q[:, :3]


def object_quat(data) -> jax.Array:
    """Object orientations as unit quaternions (w, x, y, z), [NUM_OBJECTS, 4]."""
    q = data.qpos[OBJECT_QPOS0:OBJECT_QPOS0 + 7 * NUM_OBJECTS].reshape(NUM_OBJECTS, 7)
    return q[:, 3:]


def object_vel(data) -> tuple[jax.Array, jax.Array]:
    """Object linear and angular velocities, each [NUM_OBJECTS, 3]."""
    v = data.qvel[OBJECT_QVEL0:OBJECT_QVEL0 + 6 * NUM_OBJECTS].reshape(NUM_OBJECTS, 6)
    return v[:, :3], v[:, 3:]


def gripper_vel(data) -> jax.Array:
    """Carriage linear velocity, [3]."""
    return data.qvel[GRIPPER_QPOS]


def region_pos(data) -> jax.Array:
    """Region centres (on the table surface), [NUM_REGIONS, 3]."""
    return data.mocap_pos


def quat_z_axis(quat: jax.Array) -> jax.Array:
    """World direction of each body's local z axis from quaternions [..., 4] -> [..., 3]."""
    w, x, y, z = jnp.moveaxis(quat, -1, 0)
    return jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def quat_x_axis(quat: jax.Array) -> jax.Array:
    """World direction of each body's local x axis from quaternions [..., 4] -> [..., 3]."""
    w, x, y, z = jnp.moveaxis(quat, -1, 0)
    return jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """Quaternions (w, x, y, z) of rotations about world z, [...] -> [..., 4]."""
    zero = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), zero, zero, jnp.sin(yaw / 2)], axis=-1)


def set_layout(data, gripper_xyz, obj_xyz, obj_quat, region_xyz):
    """Returns `data` with the gripper, objects and regions placed, all at rest, fingers open.

    gripper_xyz [3], obj_xyz [NUM_OBJECTS, 3], obj_quat [NUM_OBJECTS, 4], region_xyz [NUM_REGIONS, 3].
    The position servos' targets (ctrl) are set to hold the gripper where it is.
    """
    obj_q = jnp.concatenate([obj_xyz, obj_quat], axis=-1).reshape(-1)
    qpos = jnp.concatenate([gripper_xyz, jnp.zeros(2), obj_q]).astype(data.qpos.dtype)
    ctrl = jnp.concatenate([gripper_xyz, jnp.zeros(2)]).astype(data.ctrl.dtype)
    return data.replace(
        qpos=qpos,
        qvel=jnp.zeros_like(data.qvel),
        ctrl=ctrl,
        mocap_pos=region_xyz.astype(data.mocap_pos.dtype),
    )
