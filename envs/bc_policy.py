"""A learned frozen base policy: a small Flax transformer trained by behaviour cloning (``envs/train_bc.py``).

It plays the paper's frozen VLA with features a network learned, behind the same latent interface as the scripted
controller (`envs.base_policy`), so the bank, retrieval, training, evaluation, ``act`` and export run on it
unchanged:

  * ``tokens(state) -> [16, 64]``: the transformer's last hidden tokens over the scene's entities (what
    ``state.obs`` holds in an env made with ``base="bc"``);
  * ``instruction(task_id) -> [384]``: the shipped MiniLM-L6 sentence embeddings (those of the scripted policy);
  * ``latent_action(state, rng) -> [4, 16]``: the outputs of four action-query tokens, layer-normalised (rng is
    unused: the policy is deterministic);
  * ``decode(latent) -> [4, 4]``: the learned action head, a per-token MLP with a tanh output (the env control
    chunk in [-1, 1]).

What the network sees (`observe`): one feature row per entity, each object and region as the episode's camera
sees it (``state.info['view_shift']``) and the gripper exactly: the gripper (position, velocity, servo lead,
finger opening), the four objects (position, offset from the gripper and from every region, velocity,
orientation axes), the four regions (position, offset from the gripper), the fingers (closures, velocities,
command), and the instruction embedding. Token order (so that ``method.proprio_tokens`` = (0, 13) names the
gripper and the fingers, as for the scripted encoder): 0 gripper, 1-4 objects, 5-8 regions, 9-12 and 14 learned
register tokens, 13 fingers, 15 instruction.

The shipped weights (``envs/assets/bc_policy.msgpack``, with ``bc_policy.json``: the manifest of how they were
trained and what they reach) load at construction; nothing trains or downloads at first use.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from envs import scene
from envs.base_policy import SENTENCE_DIM, load_instructions
from efn_jax.interface import Shapes

WEIGHTS_FILE = os.path.join(scene.ASSET_DIR, "bc_policy.msgpack")
MANIFEST_FILE = os.path.join(scene.ASSET_DIR, "bc_policy.json")

FEATURE_DIM = 24  # per-entity input features (zero-padded)
NUM_TOKENS = 16
ENTITY_SLOTS = dict(gripper=(0,), objects=(1, 2, 3, 4), regions=(5, 6, 7, 8), fingers=(13,), instruction=(15,))
REGISTER_SLOTS = (9, 10, 11, 12, 14)
_POS = 1 / 0.1  # positions in units of 10 cm
_VEL = 1 / 0.3  # velocities in units of 30 cm/s


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """The network's shape (the shipped weights record theirs in the manifest)."""

    width: int = 64  # C: the token width
    layers: int = 4
    heads: int = 4
    mlp_dim: int = 192
    action_tokens: int = 4  # T_a
    action_dim: int = 16  # D_a
    decoder_dim: int = 64
    ctrl_dim: int = scene.CTRL_DIM


def _pad(x: jax.Array) -> jax.Array:
    return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, FEATURE_DIM - x.shape[-1])])


def observe(data, info) -> jax.Array:
    """Entity features [10, FEATURE_DIM] of one (unbatched) state: gripper, 4 objects, 4 regions, fingers (see
    the module docstring; objects and regions through the camera's ``info['view_shift']``)."""
    g = scene.gripper_pos(data)
    shift = jnp.concatenate([jnp.asarray(info["view_shift"], jnp.float32), jnp.zeros((1,), jnp.float32)])
    pos = scene.object_pos(data) + shift
    reg = scene.region_pos(data) + shift
    lin, _ = scene.object_vel(data)
    quat = scene.object_quat(data)
    fingers = scene.finger_closure(data) / scene.FINGER_MAX
    gripper = jnp.concatenate([g * _POS, scene.gripper_vel(data) * _VEL, (data.ctrl[:3] - g) * _POS * 4,
                               jnp.mean(fingers, keepdims=True)])
    to_regions = ((pos[:, None, :2] - reg[None, :, :2]) * _POS).reshape(scene.NUM_OBJECTS, -1)
    objects = jnp.concatenate([pos * _POS, (pos - g) * _POS, to_regions, lin * _VEL, scene.quat_z_axis(quat),
                               scene.quat_x_axis(quat)[:, :2]], axis=-1)
    regions = jnp.concatenate([reg * _POS, (reg - g) * _POS], axis=-1)
    finger = jnp.concatenate([fingers, data.qvel[scene.FINGER_QPOS] * _VEL,
                              data.ctrl[3:5] / scene.FINGER_MAX])
    rows = [_pad(gripper[None]), _pad(objects), _pad(regions), _pad(finger[None])]
    return jnp.concatenate(rows, axis=0).astype(jnp.float32)


class _Block(nn.Module):
    heads: int
    mlp_dim: int

    @nn.compact
    def __call__(self, x):
        h = nn.LayerNorm()(x)
        x = x + nn.MultiHeadDotProductAttention(num_heads=self.heads)(h, h)
        h = nn.LayerNorm()(x)
        return x + nn.Dense(x.shape[-1])(nn.gelu(nn.Dense(self.mlp_dim)(h)))


class ActionDecoder(nn.Module):
    """The action head: latent tokens [..., T_a, D_a] -> control chunk [..., T_a, ctrl_dim] in [-1, 1]."""

    config: BCConfig

    @nn.compact
    def __call__(self, latent):
        h = nn.gelu(nn.Dense(self.config.decoder_dim)(latent))
        return jnp.tanh(nn.Dense(self.config.ctrl_dim)(h))


class BCNetwork(nn.Module):
    """Entities [10, FEATURE_DIM] and the instruction [D_l] -> (tokens [16, C], latent action [T_a, D_a])."""

    config: BCConfig

    def setup(self):
        c = self.config
        self.embed = nn.Dense(c.width)
        self.embed_instruction = nn.Dense(c.width)
        self.kind = self.param("kind", nn.initializers.normal(0.02), (NUM_TOKENS + c.action_tokens, c.width))
        self.blocks = [_Block(c.heads, c.mlp_dim) for _ in range(c.layers)]
        self.out_norm = nn.LayerNorm()
        self.latent_head = nn.Dense(c.action_dim)
        self.decoder = ActionDecoder(c)

    def __call__(self, entities, instruction):
        return self.encode(entities, instruction)

    def encode(self, entities, instruction):
        c = self.config
        e = self.embed(entities)  # [10, C]
        x = jnp.zeros((NUM_TOKENS + c.action_tokens, c.width), e.dtype)
        x = x.at[jnp.array(ENTITY_SLOTS["gripper"] + ENTITY_SLOTS["objects"] + ENTITY_SLOTS["regions"]
                           + ENTITY_SLOTS["fingers"])].set(e)
        x = x.at[ENTITY_SLOTS["instruction"][0]].set(self.embed_instruction(instruction))
        x = x + self.kind  # learned entity-kind (and register, action-query) embeddings
        for block in self.blocks:
            x = block(x)
        x = self.out_norm(x)
        latent = self.latent_head(x[NUM_TOKENS:])
        latent = (latent - latent.mean(-1, keepdims=True)) / jnp.sqrt(latent.var(-1, keepdims=True) + 1e-6)
        return x[:NUM_TOKENS], latent

    def decode(self, latent):
        return self.decoder(latent)

    def act(self, entities, instruction):
        """The control chunk [T_a, ctrl_dim] (what behaviour cloning fits)."""
        return self.decoder(self.encode(entities, instruction)[1])


def load_manifest(path: str = MANIFEST_FILE) -> dict:
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} is missing; train the BC base policy with python -m envs.train_bc")
    with open(path) as f:
        return json.load(f)


def config_from_manifest(manifest: dict) -> BCConfig:
    return BCConfig(**manifest["network"])


def init_params(config: BCConfig, seed: int = 0):
    net = BCNetwork(config)
    return net.init(jax.random.key(seed), jnp.zeros((10, FEATURE_DIM)), jnp.zeros((SENTENCE_DIM,)),
                    method=BCNetwork.act)


def load_params(config: BCConfig, path: str = WEIGHTS_FILE):
    """The weights at ``path`` (flax msgpack) in the structure ``config`` gives."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} is missing; train the BC base policy with python -m envs.train_bc")
    with open(path, "rb") as f:
        return serialization.from_bytes(init_params(config), f.read())


def save(params, manifest: dict, weights: str = WEIGHTS_FILE, manifest_path: str = MANIFEST_FILE) -> None:
    with open(weights, "wb") as f:
        f.write(serialization.to_bytes(params))
    with open(manifest_path, "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")


@functools.lru_cache(maxsize=1)
def shipped() -> "BCPolicy":
    """The BC base policy with the shipped weights (loaded once per process)."""
    return BCPolicy()


class BCPolicy:
    """The frozen BC base policy (see module docstring); ``params`` default to the shipped weights."""

    name = "bc"

    def __init__(self, params=None, config: BCConfig | None = None, instruction_dim: int = SENTENCE_DIM):
        if instruction_dim != SENTENCE_DIM:
            raise ValueError(f"the BC base policy reads {SENTENCE_DIM}-d instruction embeddings, not {instruction_dim}")
        if params is None:
            manifest = load_manifest()
            config = config_from_manifest(manifest)
            params = load_params(config)
        self.config = config or BCConfig()
        self.params = params
        self.network = BCNetwork(self.config)
        self.shapes = Shapes(NUM_TOKENS, self.config.width, self.config.action_tokens, self.config.action_dim,
                             SENTENCE_DIM)
        data = load_instructions()
        self._instructions = data["embeddings"].astype(np.float32)
        self.instruction_texts = tuple(str(s) for s in data["instructions"])

    def __hash__(self):
        return id(self)

    def _forward(self, data, info):
        entities = observe(data, info)
        return self.network.apply(self.params, entities, self.instruction(info["task_id"]), method=BCNetwork.encode)

    def scene_tokens(self, data, info) -> jax.Array:
        """tokens of a state given as (pipeline data, info): what the env stores as ``obs``."""
        return self._forward(data, info)[0]

    # ---- the latent interface -----------------------------------------------------------------
    def tokens(self, state) -> jax.Array:
        """The last hidden scene tokens [16, C] of a single state."""
        return self.scene_tokens(state.pipeline_state, state.info)

    def instruction(self, task_id) -> jax.Array:
        """Instruction embedding [D_l] of a global task id (unit norm)."""
        return jnp.asarray(self._instructions)[task_id]

    def latent_action(self, state, rng: jax.Array) -> jax.Array:
        """Latent action tokens [T_a, D_a] of a single state (deterministic: ``rng`` is unused)."""
        del rng
        return self._forward(state.pipeline_state, state.info)[1]

    def decode(self, latent: jax.Array) -> jax.Array:
        """Latent [..., T_a, D_a] -> control chunk [..., T_a, ctrl_dim] in [-1, 1] (the learned action head)."""
        return self.network.apply(self.params, latent, method=BCNetwork.decode)

    def control(self, state, rng: jax.Array) -> jax.Array:
        """decode(latent_action): the control chunk the policy executes alone."""
        return self.decode(self.latent_action(state, rng))
