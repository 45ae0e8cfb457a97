"""Live experience growth at frozen weights (paper Sec. 3.4, App. C.1): the evaluation bank and how a wave of
rollouts enters it.

* ``starting_bank``: the eval bank. A fresh bank with room for the offline bank's rollouts (or the first
  ``per_task`` of each task and site: a deployment that starts with that much experience) plus ``max_vol``
  rollouts per task (and site) of the suite, the offline rollouts copied in (insertion order kept) and no cap yet; every
  retrieval-based method (kNN-RAG, EFN at each Vol) starts from this same bank and ``with_vol`` only sets the
  cap that growth obeys. The cap counts every stored rollout of a task, offline ones included. The paper calls
  Vol "the maximum number of stored transitions per task"; SPEC.md decides to count it in rollouts, as here.
  With room for offline + max_vol per task the bank never needs a global eviction.
* ``grow``: appends one wave. ``admit="success"`` (default) offers only finished, successful rollouts (the env's
  success flag, or ``similarity_success``: the App. C.1 detector, the final frame's Sinkhorn similarity to the
  stored successful final frames of the same task above a threshold); ``admit="all"`` offers every finished
  rollout (the paper's success-only vs all-rollouts comparison).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax import bank as bank_lib
from efn_jax.bank import ExperienceBank
from efn_jax.collect import Episodes, append_episodes_info
from efn_jax.keys import mean_max_key
from efn_jax.similarity import sinkhorn_similarity

ADMIT = ("success", "all")
DETECTORS = ("env", "similarity")
DEFAULT_SIMILARITY_THRESHOLD = 0.9


# ----------------------------------------------------------------------------------------------- the bank

def first_rollouts(bank: ExperienceBank, per_task: int | None) -> np.ndarray:
    """Slots of the stored rollouts in insertion order, at most the first ``per_task`` of each (task, site) pair
    (all when None): the bank a deployment starts from with that much experience (host)."""
    slots, _ = bank_lib.stored_rollouts(bank)
    if per_task is None:
        return slots
    groups = np.stack([np.asarray(bank.rollout_task)[slots], np.asarray(bank.rollout_site)[slots]], axis=1)
    seen: dict = {}
    keep = []
    for slot, group in zip(slots, map(tuple, groups)):
        seen[group] = seen.get(group, 0) + 1
        if seen[group] <= per_task:
            keep.append(slot)
    return np.asarray(keep, dtype=slots.dtype)


def starting_bank(offline: ExperienceBank, *, max_vol: int, num_suite_tasks: int, slot_len: int,
                  retention: str = "shortest_success", seed: int = 0, per_task: int | None = None,
                  num_sites: int = 1) -> ExperienceBank:
    """The eval bank shared by every retrieval-based method: room for all the offline rollouts plus ``max_vol``
    rollouts per suite task and site, in slots of ``max(slot_len, offline.slot_len)`` rows; the offline rollouts
    (the first ``per_task`` of each task and site, all when None) are copied in insertion order (their success
    flags, tasks, sites, lengths, instruction embeddings and executed actions kept). No cap is set
    (``vol=None``), so the copy keeps every copied rollout; ``with_vol`` sets the growth cap."""
    if int(max_vol) < 1 or int(num_suite_tasks) < 1 or int(num_sites) < 1:
        raise ValueError(f"max_vol ({max_vol}), num_suite_tasks ({num_suite_tasks}) and num_sites ({num_sites}) "
                         "must be >= 1")
    if per_task is not None and int(per_task) < 0:
        raise ValueError(f"per_task must be None or >= 0, got {per_task}")
    slots = first_rollouts(offline, per_task)
    n = len(slots)
    slot_len = max(int(slot_len), offline.slot_len)
    # room for every offline rollout whatever ``per_task`` keeps: banks of every start share one shape (one compile)
    max_rollouts = int(bank_lib.num_rollouts(offline)) + int(max_vol) * int(num_suite_tasks) * int(num_sites)
    bank = bank_lib.create(max_rollouts * slot_len, offline.token_shape, offline.action_shape,
                           offline.instruction_dim, max_rollouts, num_tasks=offline.num_tasks, vol=None,
                           retention=retention, token_dtype=offline.tokens.dtype, seed=seed)
    if n == 0:
        return bank
    s = offline.slot_len
    idx = jnp.asarray(slots, jnp.int32)
    by_slot = lambda rows: rows.reshape((offline.max_rollouts, s) + rows.shape[1:])[idx]
    return _append_copy(bank, by_slot(offline.tokens), by_slot(offline.actions), offline.rollout_instruction[idx],
                        offline.rollout_success[idx], offline.rollout_task[idx], offline.rollout_length[idx],
                        by_slot(offline.executed), offline.rollout_site[idx])


@functools.partial(jax.jit, donate_argnums=0)
def _append_copy(bank, tokens, actions, instructions, success, tasks, lengths, executed, sites):
    return bank_lib.append_rollouts(bank, tokens, actions, instructions, success, tasks, lengths, executed=executed,
                                    sites=sites)


def with_vol(bank: ExperienceBank, vol: int | None) -> ExperienceBank:
    """The same arrays under the per-task cap ``vol`` (rollouts; None = no cap). ``vol`` and ``retention`` are
    static fields of the bank, so this is free."""
    if vol is not None and int(vol) < 1:
        raise ValueError(f"vol must be None or >= 1, got {vol}")
    return bank.replace(vol=None if vol is None else int(vol))


def suite_counts(bank: ExperienceBank, task_ids) -> np.ndarray:
    """Stored rollouts of each of ``task_ids`` (host)."""
    return np.asarray(bank_lib.task_counts(bank))[np.asarray(task_ids, int)]


# ----------------------------------------------------------------------------------------------- growth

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


def admission(episodes: Episodes, admit: str = "success", success=None) -> jax.Array:
    """[E] bool: which rollouts of a wave are offered to the bank. ``success`` overrides the env's flag."""
    if admit not in ADMIT:
        raise ValueError(f"admit must be one of {ADMIT}, got {admit!r}")
    finished = episodes.finished
    if admit == "all":
        return finished
    return finished & (episodes.success if success is None else success)


def grow(bank: ExperienceBank, episodes: Episodes, instructions, admit: str = "success", success=None):
    """Offer one wave's rollouts to the bank (in env order) under its cap and retention rule.

    ``instructions [E, D_l]``; ``success [E]`` (optional) replaces the env's flag both for admission and as the
    stored success flag (the similarity detector). Returns (bank, offered [E], admitted [E]).
    """
    stored_success = episodes.success if success is None else success
    offered = admission(episodes, admit, stored_success)
    bank, admitted = append_episodes_info(bank, episodes, instructions, stored_success, admit=offered)
    return bank, offered, admitted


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
