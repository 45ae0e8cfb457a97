"""Dense Sinkhorn-similarity-shaped reward with the anti-idling penalty (paper Eq. 13, App. B.2)."""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Weights of Eq. 13; defaults are the paper's (App. B.2)."""

    w_abs: float = 0.1
    w_prog: float = 20.0
    w_mot: float = 0.3
    w_lazy: float = 20.0
    eps: float = 5e-3
    lam_time: float = 0.01
    lam_res: float = 0.0  # optional ||residual||^2 penalty (Sec. 3.3); disabled in the paper's final runs


class RewardTerms(NamedTuple):
    """Every weighted component of Eq. 13, for logging (each has the reward's shape)."""

    absolute: jnp.ndarray  # w_abs * a_t
    progress: jnp.ndarray  # w_prog * [p_t]_+
    motion: jnp.ndarray  # w_mot * m_t
    lazy: jnp.ndarray  # -w_lazy * s_next * n_t * s_stay
    time: jnp.ndarray  # -lam_time
    residual: jnp.ndarray  # -lam_res * ||residual||^2
    unclipped: jnp.ndarray  # the sum before clipping to [-1, 1]


def shaped_reward(s_next, s_cur, s_stay, config: RewardConfig = RewardConfig(), residual=None):
    """Eq. 13: r = w_abs a + w_prog [p]_+ + w_mot m - w_lazy (s_next n s_stay) - lam_time, clipped to [-1, 1].

    With a = s_next, p = s_next - s_cur, m = 1 - s_stay, n = [eps - p]_+. ``residual`` (shape
    ``[..., T_a, D_a]``), when given, adds the optional -lam_res ||residual||^2 term of Sec. 3.3.
    Returns ``(reward, RewardTerms)``; all inputs broadcast against each other.
    """
    s_next, s_cur, s_stay = (jnp.asarray(s, jnp.float32) for s in (s_next, s_cur, s_stay))
    shape = jnp.broadcast_shapes(s_next.shape, s_cur.shape, s_stay.shape)
    progress_raw = s_next - s_cur
    idle = jnp.maximum(config.eps - progress_raw, 0.0)
    absolute = config.w_abs * s_next
    progress = config.w_prog * jnp.maximum(progress_raw, 0.0)
    motion = config.w_mot * (1.0 - s_stay)
    lazy = -config.w_lazy * s_next * idle * s_stay
    time = jnp.full(shape, -config.lam_time, jnp.float32)
    if residual is None:
        res = jnp.zeros(shape, jnp.float32)
    else:
        res = -config.lam_res * jnp.sum(jnp.square(residual.astype(jnp.float32)), axis=(-2, -1))
    total = absolute + progress + motion + lazy + time + res
    terms = RewardTerms(
        *(jnp.broadcast_to(x, shape) for x in (absolute, progress, motion, lazy, time, res, total))
    )
    return jnp.clip(total, -1.0, 1.0), terms
