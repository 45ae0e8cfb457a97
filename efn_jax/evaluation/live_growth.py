"""Live growth in the frozen evaluation (Sec. 3.4, App. C.1): which rollouts of a wave count as successful, and the
jitted step that appends a wave to the bank (``efn_jax.memory.growth.grow``).

The success flag is the env's, or App. C.1's detector (``similarity_success``): an episode's final frame against
the stored successful final frames of its task, by Sinkhorn similarity above a threshold.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from efn_jax.memory.bank import ExperienceBank
from efn_jax.memory.collect import Episodes
from efn_jax.memory.growth import grow
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.similarity import sinkhorn_similarity

DETECTORS = ("env", "similarity")
DEFAULT_SIMILARITY_THRESHOLD = 0.9


def final_frames(episodes: Episodes) -> jax.Array:
    """[E, L, C]: the last recorded frame of each episode (the frame of its last decision)."""
    last = jnp.clip(episodes.steps - 1, 0, episodes.tokens.shape[1] - 1)
    return jnp.take_along_axis(episodes.tokens, last[:, None, None, None], axis=1)[:, 0]


def similarity_success(bank: ExperienceBank, frames, task_id, threshold: float = DEFAULT_SIMILARITY_THRESHOLD,
                       k: int = 8):
    """App. C.1 success detector: an episode counts as successful when its final frame's Sinkhorn similarity to
    the nearest stored *successful* final frame of the same task (best of the ``k`` closest by mean-max key
    cosine) reaches ``threshold``. ``frames [E, L, C]``, ``task_id [E]`` -> (success [E] bool, best sim [E])."""
    s_len = bank.slot_len
    final_rows = jnp.arange(bank.max_rollouts, dtype=jnp.int32) * s_len + jnp.clip(bank.rollout_length - 1, 0)
    ok = bank.rollout_valid & bank.rollout_success & (bank.rollout_length > 0)
    ref_keys = bank.keys[final_rows]  # [R, C]
    query = mean_max_key(frames)  # [E, C]
    cos = query @ ref_keys.T
    same = ok[None, :] & (bank.rollout_task[None, :] == jnp.asarray(task_id, jnp.int32)[:, None])
    cos = jnp.where(same, cos, -jnp.inf)
    k = min(int(k), bank.max_rollouts)
    top, slots = jax.lax.top_k(cos, k)  # [E, k]
    refs = bank.tokens[final_rows[slots]].astype(jnp.float32)  # [E, k, L, C]
    sims = sinkhorn_similarity(jnp.asarray(frames, jnp.float32)[:, None], refs)
    best = jnp.max(jnp.where(jnp.isfinite(top), sims, 0.0), axis=-1)
    return (best >= threshold) & jnp.isfinite(top[:, 0]), best


def make_grow(policy, admit: str = "success", detector: str = "env",
              threshold: float = DEFAULT_SIMILARITY_THRESHOLD):
    """Jitted ``grow_fn(bank, episodes) -> (bank, offered, admitted, detected_success)`` (bank donated)."""
    if detector not in DETECTORS:
        raise ValueError(f"success detector must be one of {DETECTORS}, got {detector!r}")

    def grow_fn(bank, episodes):
        instructions = jax.vmap(policy.instruction)(episodes.task_id)
        if detector == "similarity":
            success, _ = similarity_success(bank, final_frames(episodes), episodes.task_id, threshold)
        else:
            success = episodes.success
        bank, offered, admitted = grow(bank, episodes, instructions, admit, success)
        return bank, offered, admitted, success

    return jax.jit(grow_fn, donate_argnums=0)
