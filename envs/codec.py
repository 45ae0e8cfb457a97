"""Frozen latent-action codec: env control chunks (T_a, ctrl_dim) <-> latent tokens (T_a, D_a).

Each of the T_a control steps gets its own fixed orthonormal embedding E_t [ctrl_dim, D_a]
(rows orthonormal, fixed seed): encode(a)_t = scale * a_t E_t, decode(z)_t = clip(z_t E_t^T / scale,
-1, 1). decode(encode(a)) == a for controls in [-1, 1]; latent directions orthogonal to the
embedding (D_a - ctrl_dim of them per token) do not change the control, as with an action head
that maps many latents to one action. With scale 1, a control chunk in [-1, 1] gives latent entries
of typical magnitude 0.1-0.6 (|z_t| = |a_t|).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class LatentCodec:
    action_tokens: int = 4  # T_a
    ctrl_dim: int = 4
    action_dim: int = 16  # D_a
    scale: float = 1.0
    seed: int = 1

    def __post_init__(self):
        if self.action_dim < self.ctrl_dim:
            raise ValueError(f"action_dim ({self.action_dim}) must be >= ctrl_dim ({self.ctrl_dim})")
        rng = np.random.default_rng(self.seed)
        mats = [np.linalg.qr(rng.standard_normal((self.action_dim, self.ctrl_dim)))[0].T
                for _ in range(self.action_tokens)]
        object.__setattr__(self, "_embed", np.stack(mats).astype(np.float32))  # [T_a, ctrl, D_a]

    def __hash__(self):
        return hash((self.action_tokens, self.ctrl_dim, self.action_dim, self.scale, self.seed))

    @property
    def embedding(self) -> np.ndarray:
        """The fixed embeddings E [T_a, ctrl_dim, D_a] (rows orthonormal per token)."""
        return self._embed

    def encode(self, action: jax.Array) -> jax.Array:
        """Control chunk [..., T_a, ctrl_dim] -> latent tokens [..., T_a, D_a]."""
        return self.scale * jnp.einsum("...tc,tcd->...td", action, self._embed)

    def decode(self, latent: jax.Array) -> jax.Array:
        """Latent tokens [..., T_a, D_a] -> control chunk [..., T_a, ctrl_dim], clipped to [-1, 1]."""
        return jnp.clip(jnp.einsum("...td,tcd->...tc", latent, self._embed) / self.scale, -1.0, 1.0)
