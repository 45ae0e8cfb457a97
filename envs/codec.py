"""Frozen latent-action codec: env control chunks (T_a, ctrl_dim) <-> latent tokens (T_a, D_a).

All T_a control steps share one fixed embedding E [ctrl_dim, D_a] (rows orthonormal, fixed seed), as the
positions of a VLA's latent-action tokens share one codebook: encode(a)_t = scale * a_t E,
decode(z)_t = clip(z_t E^T / scale, -1, 1). decode(encode(a)) == a for controls in [-1, 1]; latent
directions orthogonal to the embedding (D_a - ctrl_dim of them per token) do not change the control, as with
an action head that maps many latents to one action. Norms scale exactly: |z_t| = scale * |a_t|.

Sharing E matters to the learner: the paper's critic sees the action tokens mean-pooled over T_a (App. B.3),
and with a shared E that pooled vector holds the chunk's mean control exactly (mean_t z_t E^T / scale). With
one random E_t per step (ENV_VERSION <= 4) it did not, and the critic's action gradient, identical for every
token, decoded into different controls at the four steps (a critic fitted to a Q of the chunk's mean control,
with either embedding: bench/probes/critic_action_view.py, its result in bench/results/README.md).

The default gain ``LATENT_GAIN = 4`` sets the units of the latent space, and with them what a residual of a
given size does to the robot: SAC explores with a residual that is near-uniform over its tanh range early on
(and again whenever the entropy target asks for it), so with the default range +-0.5 per latent entry the
random part of the executed control is ~0.3 / LATENT_GAIN of the control range per control step. With unit
gain that is ten times the base policy's own action noise and loosens grasps through the grip channel (the runs:
bench/results/learning/README.md); at gain 4 it is ~0.07,
while a saturated residual can still move a control entry by ~0.4 per step, enough to cancel the base
policy's few-cm perception and placement biases.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


LATENT_GAIN = 4.0


@dataclasses.dataclass(frozen=True)
class LatentCodec:
    action_tokens: int = 4  # T_a
    ctrl_dim: int = 4
    action_dim: int = 16  # D_a
    scale: float = 4.0  # LATENT_GAIN
    seed: int = 1

    def __post_init__(self):
        if self.action_dim < self.ctrl_dim:
            raise ValueError(f"action_dim ({self.action_dim}) must be >= ctrl_dim ({self.ctrl_dim})")
        rng = np.random.default_rng(self.seed)
        shared = np.linalg.qr(rng.standard_normal((self.action_dim, self.ctrl_dim)))[0].T  # [ctrl, D_a]
        embed = np.broadcast_to(shared, (self.action_tokens,) + shared.shape)
        object.__setattr__(self, "_embed", np.ascontiguousarray(embed, np.float32))  # [T_a, ctrl, D_a]

    def __hash__(self):
        return hash((self.action_tokens, self.ctrl_dim, self.action_dim, self.scale, self.seed))

    @property
    def embedding(self) -> np.ndarray:
        """The fixed embedding E repeated per token, [T_a, ctrl_dim, D_a] (rows orthonormal, equal for all t)."""
        return self._embed

    def encode(self, action: jax.Array) -> jax.Array:
        """Control chunk [..., T_a, ctrl_dim] -> latent tokens [..., T_a, D_a]."""
        return self.scale * jnp.einsum("...tc,tcd->...td", action, self._embed)

    def decode(self, latent: jax.Array) -> jax.Array:
        """Latent tokens [..., T_a, D_a] -> control chunk [..., T_a, ctrl_dim], clipped to [-1, 1]."""
        return jnp.clip(jnp.einsum("...td,tcd->...tc", latent, self._embed) / self.scale, -1.0, 1.0)
