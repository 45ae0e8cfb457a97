"""Dense Sinkhorn-similarity-shaped reward with the anti-idling penalty (paper Eq. 13, App. B.2), the three
similarities it reads, and the running normaliser that rescales it for SAC. Their settings, ``RewardConfig`` and
``RewardNormConfig``, are config sections (``efn_jax.config``), importable from here too."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from efn_jax.config import RewardConfig
from efn_jax.retrieval.similarity import sinkhorn_similarity


class Similarities(NamedTuple):
    """The three Sinkhorn similarities of Eq. 13 for one transition, each in [0, 1]."""

    s_next: jax.Array  # sim(F_{t+1}, F-hat+): the next frame against the retrieved step's successor
    s_cur: jax.Array  # sim(F_t, F-hat): the current frame against the retrieved step
    s_stay: jax.Array  # sim(F_{t+1}, F_t): how little the scene moved


def step_similarities(tokens, next_tokens, retrieved_tokens, successor_tokens) -> Similarities:
    """Eq. 13's similarities of transitions F_t -> F_{t+1} that retrieved F-hat (whose successor is F-hat+); all
    ``[..., L, C]`` with the same leading dims."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    tokens, next_tokens = f32(tokens), f32(next_tokens)
    return Similarities(s_next=sinkhorn_similarity(next_tokens, f32(successor_tokens)),
                        s_cur=sinkhorn_similarity(tokens, f32(retrieved_tokens)),
                        s_stay=sinkhorn_similarity(next_tokens, tokens))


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
    ``[..., T_a, D_a]``, the residual in its unit range Delta a / scale), when given, adds the optional
    -lam_res ||residual||^2 term of Sec. 3.3.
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


def reward_along_rollout(tokens, retrieved_tokens, successor_tokens, config: RewardConfig = RewardConfig()) -> dict:
    """Eq. 13 and its terms along one recorded rollout (the paper's Fig. 4): for t = 0..T-2, F_t -> F_{t+1} against
    the row retrieved at t (``retrieved_tokens[t]``) and its successor. ``[T, L, C]`` each -> dict of [T-1]."""
    sims = step_similarities(tokens[:-1], tokens[1:], retrieved_tokens[:-1], successor_tokens[:-1])
    reward, terms = shaped_reward(sims.s_next, sims.s_cur, sims.s_stay, config)
    return dict(reward=reward, **sims._asdict(), **terms._asdict())


# ----------------------------------------------------------------------------- the running normaliser
@struct.dataclass
class RunningNorm:
    """Running mean/variance of the scalar reward (exponential; the authors' beta uses momentum 0.002)."""

    mean: jax.Array
    var: jax.Array
    initialised: jax.Array


def initial_norm() -> RunningNorm:
    return RunningNorm(jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32), jnp.zeros((), bool))


def update_norm_moments(norm: RunningNorm, m, v, momentum: float) -> RunningNorm:
    """EMA of a batch's mean ``m`` and variance ``v``; the first batch initialises the statistics."""
    mean = jnp.where(norm.initialised, (1 - momentum) * norm.mean + momentum * m, m)
    var = jnp.where(norm.initialised, (1 - momentum) * norm.var + momentum * v, v)
    return RunningNorm(mean, var, jnp.ones((), bool))


def normalize(norm: RunningNorm, rewards, clip: float, gain: float = 1.0):
    """gain * (r - mean) / std, clipped to +-clip: raw Sinkhorn rewards have a high mean and a tiny variance."""
    return jnp.clip(gain * (rewards - norm.mean) / jnp.sqrt(norm.var + 1e-8), -clip, clip)
