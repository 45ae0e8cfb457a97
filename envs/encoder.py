"""Frozen scene encoder: MJX data -> scene tokens F_t [L, C], with no trainable parameters.

Every token describes one entity of the scene (or a relation between two). Its raw features
(positions, velocities, orientation axes, finger closure; `_entity_features`) pass through two banks
of fixed random Fourier features, a fine one (length scale ~2 cm in position) and a coarse one
(~20 cm), and are concatenated with a fixed random identity vector of the entity. A fixed random
orthogonal matrix finally mixes the channels. All weights come from a fixed seed.

Under the cosine / Sinkhorn similarity the fine bank makes a 2 cm move of the gripper or an object
clearly visible, the coarse bank keeps frames of the same phase of a task similar across layouts,
and the identity part keeps the transport plan matching entity to entity.

Base tokens (16), ``token_set="relational"`` (default): 0 gripper; 1-4 objects (height, velocity, orientation;
not their position on the table); 5-8 each object's xy offset from its nearest region and its height;
9-12 object relative to the gripper; 13 fingers; 14 scene motion (object speeds and heights); 15 table
(constant). ``token_set="absolute"`` (ENV_VERSION 2) has absolute object positions in 1-4 and the region
positions in 5-8 instead. With ``num_tokens < 16`` the list is truncated, with more it is padded with constant
tokens.

At a deployment site (`envs.sites`) ``encode(data, view_shift)`` sees every object and region displaced by the
site's camera shift in xy, the gripper where it is: the gripper token and the object-to-region offsets (5-8) are
unchanged, the object-to-gripper tokens (9-12) move by the shift (with ``token_set="absolute"`` also 1-8).

Why relational: layouts are drawn per episode, so a retrieved frame comes from another layout. With absolute
tokens the similarity of two frames is dominated by where things happen to stand, and the dense reward
(Eq. 13) scored a perfect-perception controller LOWER than the biased base policy (bench/probes/reward_alignment.py);
relations (object to gripper, object to region) are what a successful rollout and ours share.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene

NUM_BASE_TOKENS = 16
TOKEN_SETS = ("relational", "absolute")
FEATURE_DIM = 12
# Per-feature inverse length scales of the fine and coarse banks, by feature kind.
_POS_SCALE = (1 / 0.02, 1 / 0.2)
_VEL_SCALE = (1 / 0.15, 1 / 0.6)
_AXIS_SCALE = (1 / 0.25, 1 / 1.0)
_FINGER_SCALE = (1 / 0.008, 1 / 0.03)


def _pad(x: jax.Array) -> jax.Array:
    return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, FEATURE_DIM - x.shape[-1])])


def _scaled(parts, bank: int) -> jax.Array:
    """Concatenates (value [N, k], scale pair) parts, each multiplied by its bank's scale, padded."""
    return _pad(jnp.concatenate([v * s[bank] for v, s in parts], axis=-1))


def _entity_features(data, bank: int, token_set: str = "relational", view_shift=None) -> jax.Array:
    """Raw scaled features of the 16 base tokens for one bank, [16, FEATURE_DIM] (see `TOKEN_SETS`). A
    ``view_shift`` [2] displaces every object and region in xy (the camera of a deployment site, `envs.sites`);
    the gripper is seen where it is."""
    g = scene.gripper_pos(data)[None]
    gv = scene.gripper_vel(data)[None]
    fingers = scene.finger_closure(data)
    opening = jnp.mean(fingers, keepdims=True)[None]
    pos = scene.object_pos(data)
    lin, ang = scene.object_vel(data)
    quat = scene.object_quat(data)
    zax, xax = scene.quat_z_axis(quat), scene.quat_x_axis(quat)
    reg = scene.region_pos(data)
    if view_shift is not None:
        shift = jnp.concatenate([jnp.asarray(view_shift, pos.dtype), jnp.zeros((1,), pos.dtype)])
        pos, reg = pos + shift, reg + shift.astype(reg.dtype)
    fvel = data.qvel[scene.FINGER_QPOS][None]
    gripper = _scaled([(g, _POS_SCALE), (gv, _VEL_SCALE), (opening, _FINGER_SCALE)], bank)
    rel = _scaled([(pos - g, _POS_SCALE), (lin - gv, _VEL_SCALE)], bank)
    finger = _scaled([(fingers[None], _FINGER_SCALE), (fvel, _VEL_SCALE)], bank)
    speed = jnp.linalg.norm(lin, axis=-1)[None]
    motion = _scaled([(speed, _VEL_SCALE), (pos[None, :, 2], _POS_SCALE),
                      (jnp.linalg.norm(ang, axis=-1)[None] * 0.05, _VEL_SCALE)], bank)
    table = jnp.zeros((1, FEATURE_DIM))
    if token_set == "absolute":
        objects = _scaled([(pos, _POS_SCALE), (lin, _VEL_SCALE), (zax, _AXIS_SCALE), (xax, _AXIS_SCALE)], bank)
        regions = _scaled([(reg, _POS_SCALE)], bank)
        return jnp.concatenate([gripper, objects, regions, rel, finger, motion, table], axis=0)
    # relational: object state without its table position, and each object's offset from its nearest region
    height = pos[:, 2:3]
    objects = _scaled([(height, _POS_SCALE), (lin, _VEL_SCALE), (zax, _AXIS_SCALE), (xax, _AXIS_SCALE)], bank)
    offsets = pos[:, None, :2] - reg[None, :, :2]  # [objects, regions, 2]
    nearest = jnp.argmin(jnp.sum(jnp.square(offsets), axis=-1), axis=-1)
    to_region = jnp.take_along_axis(offsets, nearest[:, None, None], axis=1)[:, 0]
    placement = _scaled([(to_region, _POS_SCALE), (height, _POS_SCALE)], bank)
    return jnp.concatenate([gripper, objects, placement, rel, finger, motion, table], axis=0)


@dataclasses.dataclass(frozen=True)
class SceneEncoder:
    """Fixed random-feature scene encoder. Call `encode(data)` -> [num_tokens, token_dim]."""

    num_tokens: int = 16
    token_dim: int = 64
    seed: int = 0
    identity_weight: float = 0.45
    fine_weight: float = 0.75
    coarse_weight: float = 0.5
    identity_fraction: float = 0.25  # share of the channels holding the entity identity
    token_set: str = "relational"  # or "absolute" (see the module docstring)

    def __post_init__(self):
        if self.token_set not in TOKEN_SETS:
            raise ValueError(f"unknown token_set {self.token_set!r}; valid: {', '.join(TOKEN_SETS)}")
        if self.num_tokens < 1 or self.token_dim < 8:
            raise ValueError(f"need num_tokens >= 1 and token_dim >= 8, got {self.num_tokens}, {self.token_dim}")
        rng = np.random.default_rng(self.seed)
        c = self.token_dim
        n_id = max(int(round(c * self.identity_fraction)), 1)
        n_fine = (c - n_id) // 2
        n_coarse = c - n_id - n_fine
        n_all = max(self.num_tokens, NUM_BASE_TOKENS)
        ident = rng.standard_normal((n_all, n_id))
        params = dict(
            identity=(ident / np.linalg.norm(ident, axis=-1, keepdims=True)).astype(np.float32),
            w_fine=_orthogonal_frequencies(rng, n_fine),
            b_fine=rng.uniform(0, 2 * np.pi, n_fine).astype(np.float32),
            w_coarse=_orthogonal_frequencies(rng, n_coarse),
            b_coarse=rng.uniform(0, 2 * np.pi, n_coarse).astype(np.float32),
            mix=np.linalg.qr(rng.standard_normal((c, c)))[0].astype(np.float32),
        )
        object.__setattr__(self, "_params", params)

    def __hash__(self):
        return hash((self.num_tokens, self.token_dim, self.seed, self.identity_weight,
                     self.fine_weight, self.coarse_weight, self.identity_fraction, self.token_set))

    def encode(self, data, view_shift=None) -> jax.Array:
        """Scene tokens [num_tokens, token_dim] (float32) of one (unbatched) MJX data, seen through a camera that
        displaces objects and regions by ``view_shift`` [2] in xy (a deployment site's, `envs.sites`; None: none)."""
        p = self._params
        fine = _rff(_entity_features(data, 0, self.token_set, view_shift), p["w_fine"], p["b_fine"])
        coarse = _rff(_entity_features(data, 1, self.token_set, view_shift), p["w_coarse"], p["b_coarse"])
        ident = p["identity"][:NUM_BASE_TOKENS]
        base = jnp.concatenate([self.identity_weight * ident, self.fine_weight * fine,
                                self.coarse_weight * coarse], axis=-1)
        tokens = _fit_length(base, p["identity"], self.num_tokens, self.identity_weight)
        return (tokens @ p["mix"]).astype(jnp.float32)


def _orthogonal_frequencies(rng: np.random.Generator, n: int) -> np.ndarray:
    """[FEATURE_DIM, n] frequencies: columns from stacked random orthogonal bases, each of norm
    sqrt(FEATURE_DIM), so a small move changes the features equally in every direction."""
    blocks = [np.linalg.qr(rng.standard_normal((FEATURE_DIM, FEATURE_DIM)))[0] for _ in range(-(-n // FEATURE_DIM))]
    return (np.sqrt(FEATURE_DIM) * np.concatenate(blocks, axis=1)[:, :n]).astype(np.float32)


def _rff(x: jax.Array, w: np.ndarray, b: np.ndarray) -> jax.Array:
    """Random Fourier features sqrt(2/M) cos(x W + b): their dot products fall off smoothly with
    |dx| (a stationary kernel of length scale ~1 in the scaled features)."""
    return jnp.sqrt(2.0 / w.shape[1]) * jnp.cos(x @ w + b)


def _fit_length(base: jax.Array, identity: np.ndarray, num_tokens: int, id_weight: float) -> jax.Array:
    """Truncates the base tokens to `num_tokens` or pads them with constant identity-only tokens."""
    if num_tokens <= NUM_BASE_TOKENS:
        return base[:num_tokens]
    extra = identity[NUM_BASE_TOKENS:num_tokens]
    pad = jnp.zeros((num_tokens - NUM_BASE_TOKENS, base.shape[1])).at[:, :extra.shape[1]].set(id_weight * extra)
    return jnp.concatenate([base, pad], axis=0)
