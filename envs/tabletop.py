"""The batched MJX tabletop pick-and-place env (a `brax.envs.base.Env`).

One env step is one DECISION: the action is a control chunk (T_a, CTRL_DIM) of T_a control steps,
each held for `substeps` physics steps. A control step (dx, dy, dz, grip) in [-1, 1] moves the
gripper's position-servo target by scene.MOVE_SCALE * (dx, dy, dz) (kept within scene.MAX_LEAD of the gripper
and inside the workspace) and sets both finger targets to FINGER_MAX * (grip + 1) / 2 (-1 open,
+1 closed). Non-finite entries are zeroed, everything is clipped to [-1, 1], and the step is
flagged in ``info['action_invalid']`` / ``metrics['action_invalid']``. Should the physics ever
produce a non-finite state, the previous one is kept and ``info['physics_error']`` is set.

``state.obs`` holds the frozen scene tokens [L, C]; ``state.info`` holds ``task_id`` (drawn
uniformly from the env's tasks at reset), ``steps`` (decision steps), ``horizon`` (the task's, so
that `step` itself does not depend on the suite or on overrides), ``success``, the per-stage
targets, per-stage ``subgoals`` and the per-episode ``episode_noise`` the base policy draws its
perception errors from, and the episode's deployment ``site`` (int32) with its camera's ``view_shift`` [2] (m;
`envs.sites`; 0 and zeros without the ``sites`` option). The env ends its own episodes:
done = success | steps >= horizon(task).
Reward is sparse: 1 on the success step, else 0. There are no warm-up steps: objects are placed at
rest on the table, so the first decision is counted as step 1.

With ``sites=(first, count)`` each episode draws its site uniformly from ``[first, first + count)`` (a fourth
split of the reset key: the task, layout and noise of a key are those of the env without sites) and its tokens
are seen through that site's camera (`envs.sites.view_shift`: objects and regions shifted in xy, the gripper
exact). Without it (None) nothing is drawn and the env produces what ENV_VERSION 5 did.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from envs import scene, sites as sites_lib, success, tasks
from envs.encoder import SceneEncoder
from envs.layout import sample_layout

NOISE_DIM = 8  # standard normals per episode, for the base policy's perception errors


def sanitize_action(action: jax.Array, action_tokens: int) -> tuple[jax.Array, jax.Array]:
    """Reshapes to (T_a, CTRL_DIM), zeroes non-finite entries, clips to [-1, 1].

    Returns (clean action, invalid flag): the flag is set when any entry was non-finite or outside
    [-1, 1] (by more than 1e-6)."""
    a = jnp.reshape(action, (action_tokens, scene.CTRL_DIM)).astype(jnp.float32)
    finite = jnp.isfinite(a)
    a = jnp.where(finite, a, 0.0)
    invalid = jnp.any(~finite) | jnp.any(jnp.abs(a) > 1.0 + 1e-6)
    return jnp.clip(a, -1.0, 1.0), invalid


def control_targets(data, a: jax.Array) -> jax.Array:
    """Servo targets (ctrl [5]) for one control step a = (dx, dy, dz, grip) in [-1, 1]."""
    g = scene.gripper_pos(data)
    target = data.ctrl[:3] + scene.MOVE_SCALE * a[:3]
    target = jnp.clip(target, g - scene.MAX_LEAD, g + scene.MAX_LEAD)
    target = jnp.clip(target, scene.WORKSPACE_LO, scene.WORKSPACE_HI)
    finger = scene.FINGER_MAX * 0.5 * (a[3] + 1.0)
    return jnp.concatenate([target, jnp.stack([finger, finger])]).astype(data.ctrl.dtype)


def _finite(data) -> jax.Array:
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))


class TabletopEnv(Env):
    """Pick-and-place tasks in the shared tabletop scene; a suite env draws a task per episode."""

    def __init__(
        self,
        task_ids: Sequence[int],
        *,
        horizon: int | None = None,
        num_tokens: int = 16,
        token_dim: int = 64,
        action_tokens: int = 4,
        substeps: int = 4,
        encoder_seed: int = 0,
        token_set: str = "relational",
        name: str = "",
        impl: str = "jax",
        num_worlds: int | None = None,
        sites: tuple[int, int] | None = None,
        observer=None,
    ):
        if len(task_ids) == 0:
            raise ValueError("an env needs at least one task")
        self.name = name
        self.scene = scene.load_model(impl=impl)
        self.task_table = tasks.build_table(tasks.TASKS, horizon)
        self.task_ids = np.asarray(task_ids, np.int32)
        self.encoder = SceneEncoder(num_tokens=num_tokens, token_dim=token_dim, seed=encoder_seed, token_set=token_set)
        self.action_tokens = int(action_tokens)
        self.substeps = int(substeps)
        self.sites = None if sites is None else sites_lib.site_range(sites)  # (first, count) or None
        self._template = scene.make_data(self.scene, num_worlds)
        # a base policy whose own features are the tokens (``scene_tokens(data, info)`` and ``shapes``;
        # envs.make(base="bc")); None: the frozen scene encoder's
        self.observer = observer

    # ---- brax Env interface -------------------------------------------------------------------
    @property
    def observation_size(self):
        """Shape (L, C) of the token observation."""
        if self.observer is not None:
            return tuple(self.observer.shapes.token_shape)
        return (self.encoder.num_tokens, self.encoder.token_dim)

    @property
    def action_size(self) -> int:
        """Flat size T_a * CTRL_DIM; `step` takes the action as (T_a, CTRL_DIM) or flat."""
        return self.action_tokens * scene.CTRL_DIM

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.action_tokens, scene.CTRL_DIM)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def decision_dt(self) -> float:
        """Simulated seconds per decision step."""
        return float(self.scene.mj_model.opt.timestep) * self.substeps * self.action_tokens

    def reset(self, rng: jax.Array) -> State:
        """Draws a task (uniform over this env's tasks), a layout, the episode's noise (and its site)."""
        if self.sites is None:
            k_task, k_layout, k_noise = jax.random.split(rng, 3)
            site, shift = jnp.zeros((), jnp.int32), jnp.zeros((2,), jnp.float32)
        else:  # split(rng, 4)[:3] == split(rng, 3) (JAX's partitionable threefry): the same task, layout and noise
            k_task, k_layout, k_noise, k_site = jax.random.split(rng, 4)
            site = sites_lib.draw_site(k_site, self.sites)
            shift = sites_lib.view_shift(site)
        task_id = jnp.asarray(self.task_ids)[jax.random.randint(k_task, (), 0, len(self.task_ids))]
        lay = sample_layout(k_layout, self.task_table, task_id, self.scene.object_half_sizes)
        data = scene.set_layout(self._template, lay["gripper"], lay["obj_pos"], lay["obj_quat"], lay["region_pos"])
        subgoals = self.subgoals(data, lay["target_obj"], lay["target_region"])
        info = dict(
            task_id=task_id.astype(jnp.int32),
            steps=jnp.zeros((), jnp.int32),
            horizon=jnp.asarray(self.task_table.horizon)[task_id],
            success=jnp.zeros((), bool),
            target_obj=lay["target_obj"],
            target_region=lay["target_region"],
            layout=lay["perm"],
            subgoals=subgoals,
            episode_noise=jax.random.normal(k_noise, (NOISE_DIM,), jnp.float32),
            action_invalid=jnp.zeros((), bool),
            physics_error=jnp.zeros((), bool),
            site=site,
            view_shift=shift,
        )
        metrics = dict(success=jnp.zeros(()), subgoals=self._subgoal_metric(subgoals, lay["target_obj"]),
                       action_invalid=jnp.zeros(()))
        return State(pipeline_state=data, obs=self.encode(data, info), reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One decision: T_a control steps of `substeps` physics steps each."""
        a, invalid = sanitize_action(action, self.action_tokens)
        data, blew_up = self._simulate(state.pipeline_state, a)
        info = dict(state.info)
        ok = self.is_success(data, info["target_obj"], info["target_region"])
        steps = info["steps"] + 1
        done = ok | (steps >= info["horizon"])
        subgoals = self.subgoals(data, info["target_obj"], info["target_region"])
        info.update(steps=steps, success=ok, subgoals=subgoals, action_invalid=invalid,
                    physics_error=blew_up)
        metrics = dict(success=ok.astype(jnp.float32), subgoals=self._subgoal_metric(subgoals, info["target_obj"]),
                       action_invalid=invalid.astype(jnp.float32))
        return state.replace(pipeline_state=data, obs=self.encode(data, info), reward=ok.astype(jnp.float32),
                             done=done.astype(jnp.float32), metrics=metrics, info=info)

    def encode(self, data, info) -> jax.Array:
        """The scene tokens of `data` as the episode's camera sees them (``info['view_shift']``; without the
        ``sites`` option the encoder is called as in ENV_VERSION 5, with no shift); with an ``observer``, its tokens."""
        if self.observer is not None:
            return self.observer.scene_tokens(data, info)
        return self.encoder.encode(data, None if self.sites is None else info["view_shift"])

    # ---- physics and checks -------------------------------------------------------------------
    def _simulate(self, data, action_chunk):
        """Runs the chunk -> (data, blew_up); keeps the previous state should the physics blow up."""
        m = self.scene.mjx_model

        def physics(d, _):
            return mjx.step(m, d), None

        def control(d, a_t):
            d = d.replace(ctrl=control_targets(d, a_t))
            return jax.lax.scan(physics, d, None, length=self.substeps)[0], None

        new = jax.lax.scan(control, data, action_chunk)[0]
        ok = _finite(new)
        return new.where(~ok, data), ~ok  # Data.where: Warp's contacts are shared by all worlds, not per env

    def is_success(self, data, target_obj, target_region) -> jax.Array:
        """Physical success check of a (single) state; see `envs.success.is_success`."""
        return success.is_success(data, target_obj, target_region, self.scene.object_half_sizes)

    def subgoals(self, data, target_obj, target_region) -> jax.Array:
        """[2] bool: each stage's object rests in its region (absent stages count as met)."""
        return success.subgoals_met(data, target_obj, target_region, self.scene.object_half_sizes)

    @staticmethod
    def _subgoal_metric(subgoals, target_obj):
        present = (target_obj >= 0).astype(jnp.float32)
        return jnp.sum(subgoals * present) / jnp.sum(present)
