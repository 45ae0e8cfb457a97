"""The frozen base policy shipped with the suites; it plays the paper's frozen VLA.

It implements the latent interface (SPEC "The latent interface"):
  * ``tokens(state) -> [L, C]``: the frozen scene encoder (`envs.encoder`), what ``state.obs`` holds;
  * ``instruction(task_id) -> [D_l]``: MiniLM-L6 sentence embeddings computed offline
    (`envs/make_instruction_embeddings.py`) and shipped in ``envs/assets/instructions.npz``;
  * ``latent_action(state, rng) -> [T_a, D_a]`` and the frozen codec ``decode`` / ``encode``.

The controller behind ``latent_action`` is a stateless scripted pick-and-place (its phase is read
off the geometry and ``state.info['subgoals']``), competent but imperfect in ways a residual that
sees the tokens can correct:
  * object-dependent perception offsets of the grasp point (`OBJECT_OFFSET`) plus per-episode noise;
  * region-dependent placement bias (`REGION_BIAS`) plus per-episode noise;
  * premature release in the second stage of long tasks (per-episode, `premature_prob`);
  * small per-decision action noise from the caller's rng;
  * at a deployment site (`envs.sites`), the site's camera shift: the controller perceives every object and region
    displaced by ``state.info['view_shift']`` (its gripper exactly), as the tokens do, so it aligns the gripper
    with the perceived object and misses by the shift. One frame cannot reveal the shift; a successful rollout of
    the same site shows, at its grasp, where the object really is relative to what the camera sees.
The per-episode draws come from ``state.info['episode_noise']`` (sampled by the env at reset), so
the policy holds no Python state: every method is pure, jittable and vmappable.
"""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr

from envs import scene, success, tasks
from efn_jax.interface import Shapes
from envs.codec import LatentCodec

INSTRUCTIONS_FILE = os.path.join(scene.ASSET_DIR, "instructions.npz")
SENTENCE_DIM = 384

# Systematic errors of the scripted perception (m): grasp-point offset per object (x, y) and
# placement bias per region (x, y). Each is a fixed fact about the scene a residual can learn.
OBJECT_OFFSET = np.array([[0.012, 0.004], [-0.014, 0.008], [0.010, -0.012], [-0.006, 0.014]], np.float32)
REGION_BIAS = np.array([[0.004, 0.006], [0.024, 0.0], [-0.006, -0.026], [-0.02, 0.018]], np.float32)
# An object counts as held when the fingers are partly closed and it is SEEN within this xy distance of the grasp
# point (m). At a site a grasp that really is on the object sees it the site's shift away, so
# `envs.sites.SITE_SHIFT_MAX` stays below this radius: a corrected grasp is always recognised as one.
NEAR_XY = 0.03
RELATIVE_TOKENS = 9  # the relational encoder's first object-relative-to-gripper token (envs/encoder.py)


# The latent interface's shapes are the library's own (one definition of L, C, T_a, D_a, D_l).
PolicyShapes = Shapes


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Knobs of the scripted controller (distances in m)."""

    hover_z: float = 0.14  # approach height (finger tips clear the tallest object)
    carry_z: float = 0.15  # transport height
    # The phase gates below are coarse on purpose: the servo goal is always the believed point, so the base
    # policy aligns itself exactly while it descends or lowers, and a residual can hold the gripper up to the
    # gate's width away from that belief (towards the true point) without stalling the phase machine. With
    # 6 mm / 1 cm gates a privileged corrective residual gained 8 points at most; with these ~19 (spatial)
    # and ~29 (long) (ENV_VERSION 4, bench/results/residual_ceiling.md).
    align_tol: float = 0.02  # xy error below which the gripper descends onto the object
    place_tol: float = 0.025  # xy error below which the held object is lowered onto the region
    far_xy: float = 0.035  # xy error above which the approach runs at hover height
    rise_xy: float = 0.03  # a gripper below hover height with a larger xy error rises first
    grasp_z_min: float = 0.03  # lowest grasp height (finger tips just above the table)
    release_clearance: float = 0.008  # object bottom height at which it is released
    grasp_noise: float = 0.012  # per-episode std of the grasp-point error (per axis)
    place_noise: float = 0.014  # per-episode std of the placement error (per axis)
    premature_prob: float = 0.2  # long tasks: chance per episode of releasing stage 2 early
    premature_dist: float = 0.05  # ... as soon as the held object is this close (xy) to its target
    action_noise: float = 0.03  # per-decision std of the move commands (in [-1, 1] units)
    systematic_errors: float = 1.0  # multiplies OBJECT_OFFSET and REGION_BIAS (0: an "oracle" without them)
    # True: the controller knows the deployment site's camera shift and perceives objects and regions where they
    # are (the site demonstrator of envs.demos); the tokens still look through the site's camera
    sees_site: bool = False


# The site demonstrator (envs.spec's ``demonstrator``, the person who shows the robot a task at a new site): it knows
# the site's camera shift and has none of the base policy's perception errors, so its executed actions carry the
# correction a site needs. At the 16 held-out sites it succeeds in 128 of 128 object episodes (CPU, seed 5).
DEMONSTRATOR = ControllerConfig(systematic_errors=0.0, premature_prob=0.0, grasp_noise=0.0, place_noise=0.0,
                                sees_site=True)


def load_instructions(path: str = INSTRUCTIONS_FILE) -> dict:
    """The shipped instruction data: task names, instruction strings and embeddings [T, 384]."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} is missing; regenerate it with envs/make_instruction_embeddings.py")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _projection(dim: int, seed: int = 2) -> np.ndarray | None:
    """Fixed orthonormal map [384, dim] used when instruction_dim != 384 (None when equal)."""
    if dim == SENTENCE_DIM:
        return None
    rng = np.random.default_rng(seed)
    q = np.linalg.qr(rng.standard_normal((max(dim, SENTENCE_DIM), min(dim, SENTENCE_DIM))))[0]
    return (q if dim < SENTENCE_DIM else q.T).astype(np.float32)


PHASES = ("retreat", "release", "lift", "carry", "lower", "open", "rise", "approach", "descend", "close")


class BasePolicy:
    """Frozen base policy bound to an env's scene, task table and encoder (see module docstring)."""

    def __init__(self, env, action_dim: int = 16, instruction_dim: int = SENTENCE_DIM,
                 config: ControllerConfig = ControllerConfig(), codec_seed: int = 1):
        self.config = config
        self.encoder = env.encoder
        self.half_sizes = np.asarray(env.scene.object_half_sizes)
        self.shapes = Shapes(env.encoder.num_tokens, env.encoder.token_dim, env.action_tokens, action_dim,
                             instruction_dim)
        self.codec = LatentCodec(env.action_tokens, scene.CTRL_DIM, action_dim, seed=codec_seed)
        data = load_instructions()
        expected = [tasks.full_name(t) for t in tasks.TASKS]
        if list(data["task_names"]) != expected:
            raise ValueError("instructions.npz does not match the task table; rerun "
                             "envs/make_instruction_embeddings.py")
        emb = data["embeddings"].astype(np.float32)
        proj = _projection(instruction_dim)
        if proj is not None:
            emb = emb @ proj
            emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
        self._instructions = emb
        self.instruction_texts = tuple(str(s) for s in data["instructions"])

    # ---- the latent interface -----------------------------------------------------------------
    def tokens(self, state) -> jax.Array:
        """Frozen scene tokens [L, C] of a single state (equal to ``state.obs``: seen through the episode's
        camera, ``state.info['view_shift']``)."""
        return self.encoder.encode(state.pipeline_state, state.info.get("view_shift"))

    def instruction(self, task_id) -> jax.Array:
        """Instruction embedding [D_l] of a global task id (unit norm)."""
        return jnp.asarray(self._instructions)[task_id]

    def encode(self, action: jax.Array) -> jax.Array:
        """Env control chunk [..., T_a, ctrl_dim] -> latent [..., T_a, D_a]."""
        return self.codec.encode(action)

    def decode(self, latent: jax.Array) -> jax.Array:
        """Latent [..., T_a, D_a] -> env control chunk [..., T_a, ctrl_dim] in [-1, 1]."""
        return self.codec.decode(latent)

    @property
    def control_gain(self) -> float:
        """Control units per latent unit of the codec where it does not clip (1 / its scale): the residual's bound
        is converted at it (efn_jax.interface.BasePolicy)."""
        return 1.0 / self.codec.scale

    def latent_action(self, state, rng: jax.Array) -> jax.Array:
        """The base policy's latent action tokens [T_a, D_a] for one state."""
        return self.encode(self.control(state, rng))

    def control(self, state, rng: jax.Array) -> jax.Array:
        """The scripted control chunk [T_a, ctrl_dim] for one state (decode(latent_action))."""
        goal, grip, _ = self._plan(state.pipeline_state, state.info)
        chunk = _chunk_towards(state.pipeline_state.ctrl[:3], goal, self.shapes.action_tokens)
        noise = self.config.action_noise * jax.random.normal(rng, chunk.shape)
        moves = jnp.clip(chunk + noise, -1.0, 1.0)
        grips = jnp.full((self.shapes.action_tokens, 1), grip)
        return jnp.concatenate([moves, grips], axis=-1)

    def _placed(self, data, info) -> jax.Array:
        return _placed_loose(data, info, self.half_sizes)

    def perceived_points(self, state) -> tuple[jax.Array, jax.Array]:
        """(p_hat [2], r_hat [2]): where the controller believes the current stage's grasp point and placement
        point are (all perception errors included, the site's camera shift among them)."""
        v = self._perceive(state.pipeline_state, state.info)
        return v["p_hat"], v["r_hat"]

    def relation_token(self, state) -> jax.Array:
        """The index of the token holding the current stage's target object relative to the gripper (the
        relational encoder's tokens 9-12, ``envs.encoder``), int32."""
        return (RELATIVE_TOKENS + self._perceive(state.pipeline_state, state.info)["obj"]).astype(jnp.int32)

    def phase(self, state) -> jax.Array:
        """Index into `PHASES` of the controller's current phase (for logging and tests)."""
        return self._plan(state.pipeline_state, state.info)[2]

    # ---- the scripted controller --------------------------------------------------------------
    def _plan(self, data, info) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Goal position [3] for the servo target, grip command (+1 close, -1 open), phase index."""
        return _select(self._phases(self._perceive(data, info)))

    def _perceive(self, data, info) -> dict:
        """What the controller believes: the current stage's target object and region (with the
        perception errors; objects and regions seen through the site's camera, ``info['view_shift']``), the
        gripper (exact), and whether the object is held. Physical facts stay true: finger closure, heights, and
        whether an object rests in its region (object and region are shifted alike, so it reads the same)."""
        cfg = self.config
        n = info["episode_noise"]
        placed = self._placed(data, info)
        stage = jnp.where((info["target_obj"][1] >= 0) & placed[0], 1, 0)
        obj = jnp.maximum(info["target_obj"][stage], 0)
        reg = jnp.maximum(info["target_region"][stage], 0)
        g = scene.gripper_pos(data)
        p = scene.object_pos(data)[obj]
        shift = None if cfg.sees_site else info.get("view_shift")
        seen = p if shift is None else p.at[:2].add(shift)  # the target object as the camera sees it
        closure = jnp.mean(scene.finger_closure(data))
        near = (jnp.linalg.norm(seen[:2] - g[:2]) < NEAR_XY) & (jnp.abs(p[2] - g[2]) < 0.04)
        held = (closure > 0.008) & (closure < scene.FINGER_MAX - 0.004) & near
        return dict(
            obj=obj, reg=reg, g=g, hold=data.ctrl[:3], closure=closure, held=held,
            finished=placed[stage] & ~held,
            premature=(stage == 1) & (ndtr(n[4]) < cfg.premature_prob),
            p_hat=seen[:2] + cfg.systematic_errors * jnp.asarray(OBJECT_OFFSET)[obj] + cfg.grasp_noise * n[0:2],
            r_hat=(scene.region_pos(data)[reg, :2] + (0.0 if shift is None else shift)  # the region, as seen
                   + cfg.systematic_errors * jnp.asarray(REGION_BIAS)[reg] + cfg.place_noise * n[2:4]),
            grasp_z=jnp.maximum(p[2], cfg.grasp_z_min),
            bottom=success.lowest_corner_z(p, scene.object_quat(data)[obj], jnp.asarray(self.half_sizes)[obj]),
        )

    def _phases(self, v: dict) -> list:
        """(condition, goal, grip) per phase, in the order of `PHASES` (the first that holds wins)."""
        cfg = self.config
        g, held = v["g"], v["held"]
        e_obj = jnp.linalg.norm(v["p_hat"] - g[:2])
        e_reg = jnp.linalg.norm(v["r_hat"] - g[:2])
        low = g[2] < cfg.hover_z - 0.02
        up = jnp.array([g[0], g[1], cfg.carry_z])
        rise = jnp.array([g[0], g[1], cfg.hover_z])
        approach = jnp.concatenate([v["p_hat"], jnp.where(e_obj > cfg.far_xy, cfg.hover_z, g[2])[None]])
        descend = jnp.concatenate([v["p_hat"], v["grasp_z"][None]])
        carry = jnp.concatenate([v["r_hat"], jnp.array([cfg.carry_z])])
        lower = jnp.concatenate([v["r_hat"], (g[2] - (v["bottom"] - cfg.release_clearance))[None]])
        release = (e_reg <= cfg.place_tol) & (v["bottom"] <= cfg.release_clearance)
        early_drop = v["premature"] & (e_reg < cfg.premature_dist) & ~low
        return [
            (v["finished"], up, -1.0),  # retreat
            (held & (release | early_drop), v["hold"], -1.0),  # release
            (held & (e_reg > cfg.place_tol) & (g[2] < cfg.carry_z - 0.02), up, 1.0),  # lift
            (held & (e_reg > cfg.place_tol), carry, 1.0),  # carry
            (held, lower, 1.0),  # lower
            (v["closure"] > scene.FINGER_OPEN_MAX, v["hold"], -1.0),  # open (missed or lost grasp)
            ((e_obj > cfg.rise_xy) & low, rise, -1.0),  # rise
            (e_obj > cfg.align_tol, approach, -1.0),  # approach
            (g[2] - v["grasp_z"] >= 0.008, descend, -1.0),  # descend
            (jnp.array(True), descend, 1.0),  # close
        ]


def _placed_loose(data, info, half_sizes) -> jax.Array:
    """[2] bool per stage: object centre in its region and standing on the table (moving or not)."""
    obj = jnp.maximum(info["target_obj"], 0)
    reg = jnp.maximum(info["target_region"], 0)
    inside = success.objects_in_regions(data)[obj, reg]
    low = success.lowest_corner_z(scene.object_pos(data), scene.object_quat(data), jnp.asarray(half_sizes))[obj]
    return inside & (low < success.ON_TABLE_TOL)


def _select(phases):
    """First phase whose condition holds -> (goal, grip, index); the last condition must be True."""
    goal, grip, index = phases[-1][1], jnp.asarray(phases[-1][2]), jnp.asarray(len(phases) - 1)
    for i in reversed(range(len(phases) - 1)):
        cond, g, gr = phases[i]
        goal = jnp.where(cond, g, goal)
        grip = jnp.where(cond, gr, grip)
        index = jnp.where(cond, i, index)
    return goal, grip, index


def _chunk_towards(target: jax.Array, goal: jax.Array, steps: int) -> jax.Array:
    """Move commands [steps, 3] in [-1, 1] that bring the servo target to `goal` as fast as allowed."""
    out = []
    remaining = goal - target
    for _ in range(steps):
        d = jnp.clip(remaining / scene.MOVE_SCALE, -1.0, 1.0)
        remaining = remaining - d * scene.MOVE_SCALE
        out.append(d)
    return jnp.stack(out)
