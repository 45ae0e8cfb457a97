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
  success flag, or another detector's: ``efn_jax.evaluation.live_growth``); ``admit="all"`` offers every finished
  rollout (the paper's success-only vs all-rollouts comparison).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from efn_jax.memory import bank as bank_lib
from efn_jax.memory.bank import ExperienceBank
from efn_jax.memory.collect import Episodes, append_episodes_info

ADMIT = ("success", "all")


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


# ----------------------------------------------------------------------------------------------- growth in training

@struct.dataclass
class EpisodeRecord:
    """Every training env's episode as it is played, so that its successes can join the training bank
    (``BankConfig.grow``). Two slots per env: one records the running episode, the other keeps the last episode
    that ended in success (``pending``) whole until ``grow_from_record`` appends it."""

    tokens: jax.Array  # [E, 2, H, L, C] the frame before each decision
    base: jax.Array  # [E, 2, H, T_a, D_a] a0 at that frame
    executed: jax.Array  # [E, 2, H, T_a, D_a] a0 + Delta a executed there
    slot: jax.Array  # [E] int32 the slot the running episode records into
    length: jax.Array  # [E] int32 decisions of the running episode so far
    pending: jax.Array  # [E] bool: the other slot holds a successful episode not yet appended
    pending_length: jax.Array  # [E] int32
    pending_task: jax.Array  # [E] int32
    pending_site: jax.Array  # [E] int32


def empty_record(num_envs: int, horizon: int, token_shape, action_shape) -> EpisodeRecord:
    """A record with nothing in it."""
    e, z = int(num_envs), lambda shape: jnp.zeros(shape, jnp.float32)
    i32 = lambda: jnp.zeros((e,), jnp.int32)
    return EpisodeRecord(z((e, 2, horizon) + tuple(token_shape)), z((e, 2, horizon) + tuple(action_shape)),
                         z((e, 2, horizon) + tuple(action_shape)), i32(), i32(), jnp.zeros((e,), bool), i32(), i32(),
                         i32())


def record_step(record: EpisodeRecord, tokens, base, executed, done, success, task, site) -> EpisodeRecord:
    """The record after one decision of every env: its frame and actions written at the running episode's next step
    (steps past the record's horizon are not kept); where the decision ended the episode in success, that episode
    becomes the pending one and the next episode records into the other slot."""
    e, h = record.length.shape[0], record.tokens.shape[2]
    envs, t = jnp.arange(e), jnp.minimum(record.length, h - 1)
    fits = (record.length < h)[:, None, None]
    put = lambda array, x: array.at[envs, record.slot, t].set(jnp.where(fits, x, array[envs, record.slot, t]))
    done, won = done.astype(bool), done.astype(bool) & success.astype(bool)
    steps = jnp.minimum(record.length + 1, h)
    return record.replace(
        tokens=put(record.tokens, tokens), base=put(record.base, base), executed=put(record.executed, executed),
        slot=jnp.where(won, 1 - record.slot, record.slot), length=jnp.where(done, 0, record.length + 1),
        pending=record.pending | won, pending_length=jnp.where(won, steps, record.pending_length),
        pending_task=jnp.where(won, task, record.pending_task), pending_site=jnp.where(won, site, record.pending_site))


def grow_from_record(bank: ExperienceBank, record: EpisodeRecord, instructions, cap: int, first_own_uid: int):
    """Appends every env's pending successful episode, in env order, while its task and site hold fewer than
    ``cap`` rollouts of the policy's own (those inserted as uid >= ``first_own_uid``); the others are dropped.
    ``instructions [E, D_l]`` of the pending tasks. Returns (bank, record with nothing pending, admitted [E])."""
    own = bank.rollout_valid & (bank.rollout_uid >= first_own_uid)
    group = lambda task, site: (task[:, None] == bank.rollout_task[None]) & (site[:, None] == bank.rollout_site[None])
    stored = jnp.sum(own[None] & group(record.pending_task, record.pending_site), axis=1)
    same = (record.pending_task[:, None] == record.pending_task[None]) & \
        (record.pending_site[:, None] == record.pending_site[None])
    e = record.pending.shape[0]
    earlier = jnp.sum(same & record.pending[None] & (jnp.arange(e)[None] < jnp.arange(e)[:, None]), axis=1)
    admit = record.pending & (stored + earlier < cap)
    done_slot = 1 - record.slot
    take = lambda x: x[jnp.arange(e), done_slot]
    t = min(record.tokens.shape[2], bank.slot_len)
    bank, admitted, _ = bank_lib.append_rollouts_info(
        bank, take(record.tokens)[:, :t], take(record.base)[:, :t], instructions, jnp.ones((e,), bool),
        record.pending_task, jnp.minimum(record.pending_length, t), admit=admit, executed=take(record.executed)[:, :t],
        sites=record.pending_site)
    return bank, record.replace(pending=jnp.zeros_like(record.pending)), admitted
