"""The latent interface a frozen base policy exposes to EFN (SPEC "The latent interface").

Wrap your own frozen policy (a real VLA) by implementing these four pure, jittable functions over one env's
state; everything in efn_jax (bank, retrieval, act, training, eval) only talks to this interface.
"""
from __future__ import annotations

from typing import Any, Protocol

import jax


class BasePolicy(Protocol):
    def tokens(self, state: Any) -> jax.Array:
        """F_t [L, C]: frozen visual/scene token features of the current frame."""

    def instruction(self, task_id: jax.Array) -> jax.Array:
        """l [D_l]: the frozen instruction embedding of the episode's task."""

    def latent_action(self, state: Any, rng: jax.Array) -> jax.Array:
        """a0_t [T_a, D_a]: the base policy's latent action tokens."""

    def decode(self, latent: jax.Array) -> jax.Array:
        """The frozen action head: latent tokens [T_a, D_a] -> env control."""
