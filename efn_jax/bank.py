"""Experience bank: fixed-capacity device arrays (a pytree) of rollouts and their steps (Sec. 3.2, App. B.1).

Layout. Rows are grouped in ``max_rollouts`` fixed *slots* of ``slot_len = capacity // max_rollouts`` rows:
step ``t`` of the rollout in slot ``s`` lives at row ``s * slot_len + t``. Appending, evicting and the
successor link are then O(1) index arithmetic, jittable with static shapes.

Every stored step is the paper's tuple E_{m,n} = (l_m, F_{m,n}, k_{m,n}, a^(0)_{m,n}) (App. B.1): token
features, mean-max key (Eq. 1-2), base latent action, and (per rollout) the instruction embedding; with it the
latent action EFN executed, a_t = a^(0)_t + Delta a_t (Sec. 3.3; = a^(0) for rollouts offered without it), and
(per rollout) the deployment site s_m it was collected at (0 for a fixed scene). Retrieval can be scoped to one
site (``retrieval.retrieve(..., site=)``, Sec. 3.4: each site grows its own experience).

Retention under a per-task volume cap ``vol`` counted in rollouts, per task and site in a bank of several sites
(Sec. 3.4, App. B.4 "prioritize shorter successful episodes"; Sec. 3.4 "reservoir sampling or recency-aware
replacement"):

* ``shortest_success`` (default): at the cap the victim is the task's worst rollout (failed before
  successful, then the longest, then the oldest); the new rollout replaces it only if it is at least as good
  (successful beats failed; with equal success, shorter or equal length wins), otherwise it is not admitted.
* ``fifo``: the task's oldest rollout is replaced.
* ``reservoir``: the n-th rollout offered for the task is admitted with probability vol / n and replaces a
  uniformly random rollout of that task (classic reservoir sampling, Algorithm R; uses ``bank.rng``).

Under the cap a free slot is taken (searching from ``cursor``); when no slot is free at all, the same rule
is applied over all stored rollouts (global eviction; for ``reservoir`` with n = rollouts offered in total
and the limit ``max_rollouts``). Invalid rows and slots always hold canonical empty values (zeros, -1,
False), so ``save``/``load`` round-trips exactly.

The jitted functions are pure; to update a large bank in place, jit them with ``donate_argnums=0``.
``save``/``load`` are host-side (NumPy) and write the paper's layout: one JSON line per step (App. B.1).
"""
from __future__ import annotations

import functools
import json
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from efn_jax.keys import mean_max_key

RETENTIONS = ("shortest_success", "fifo", "reservoir")
_INT32_MAX = np.iinfo(np.int32).max


@struct.dataclass
class ExperienceBank:
    # --- per row [N] ---
    keys: jax.Array  # [N, C] float32, unit-norm mean-max keys (Eq. 1-2)
    tokens: jax.Array  # [N, L, C] token features F
    actions: jax.Array  # [N, T_a, D_a] base latent actions a^(0)
    executed: jax.Array  # [N, T_a, D_a] float32 executed latent actions a_t = a0_t + Delta a (= actions if not given)
    rollout_id: jax.Array  # [N] int32 global rollout id, -1 for empty rows
    step_idx: jax.Array  # [N] int32 step index inside its rollout
    successor: jax.Array  # [N] int32 row of the next step, -1 when none (last step or empty)
    valid: jax.Array  # [N] bool
    # --- per rollout slot [R] ---
    rollout_instruction: jax.Array  # [R, D_l] float32 instruction embedding
    rollout_length: jax.Array  # [R] int32 number of stored steps
    rollout_success: jax.Array  # [R] bool
    rollout_task: jax.Array  # [R] int32
    rollout_site: jax.Array  # [R] int32 deployment site the rollout was collected at (0 for a fixed scene; -1 empty)
    rollout_valid: jax.Array  # [R] bool
    rollout_uid: jax.Array  # [R] int32 global id (-1 empty)
    rollout_inserted: jax.Array  # [R] int32 insertion order (for fifo)
    # --- per task [num_tasks] ---
    task_seen: jax.Array  # [num_tasks] int32 rollouts offered per task (reservoir sampling)
    # --- scalars ---
    cursor: jax.Array  # int32 next slot tried for insertion
    num_inserted: jax.Array  # int32 rollouts ever inserted (next uid)
    rng: jax.Array  # PRNG key for reservoir retention
    # --- static ---
    slot_len: int = struct.field(pytree_node=False, default=1)
    vol: int | None = struct.field(pytree_node=False, default=None)
    retention: str = struct.field(pytree_node=False, default="shortest_success")
    num_tasks: int = struct.field(pytree_node=False, default=1)

    @property
    def capacity(self) -> int:
        return self.keys.shape[0]

    @property
    def max_rollouts(self) -> int:
        return self.rollout_length.shape[0]

    @property
    def token_shape(self) -> tuple[int, int]:
        return tuple(self.tokens.shape[1:])

    @property
    def action_shape(self) -> tuple[int, int]:
        return tuple(self.actions.shape[1:])

    @property
    def instruction_dim(self) -> int:
        return self.rollout_instruction.shape[1]

    def row_slot(self, rows: jax.Array) -> jax.Array:
        """Rollout slot of each row."""
        return rows // self.slot_len


class BankFormatError(ValueError):
    """A saved bank on disk is missing, truncated or inconsistent; the message names the file."""


# ----------------------------------------------------------------------------------------------------------
# Creation
# ----------------------------------------------------------------------------------------------------------


def create(capacity: int, token_shape, action_shape, instruction_dim: int, max_rollouts: int, *,
           num_tasks: int = 1, vol: int | None = None, retention: str = "shortest_success",
           token_dtype=jnp.float32, seed: int = 0) -> ExperienceBank:
    """An empty bank of ``capacity`` rows in ``max_rollouts`` slots of ``capacity // max_rollouts`` rows.

    Each array is allocated once (``jnp.zeros``/``jnp.full``): 1M rows of (16, 64) float32 tokens and
    (4, 16) actions (base and executed) take about 4.8 GB. Empty rows: rollout_id -1, step_idx -1, successor -1,
    valid False; empty slots: rollout_task and rollout_site -1.
    """
    capacity, max_rollouts, num_tasks = int(capacity), int(max_rollouts), int(num_tasks)
    if capacity <= 0 or max_rollouts <= 0 or capacity % max_rollouts:
        raise ValueError(f"capacity ({capacity}) must be a positive multiple of max_rollouts ({max_rollouts})")
    if retention not in RETENTIONS:
        raise ValueError(f"unknown retention {retention!r}; use one of {RETENTIONS}")
    if vol is not None and int(vol) < 1:
        raise ValueError(f"vol must be None or >= 1, got {vol}")
    if num_tasks < 1:
        raise ValueError(f"num_tasks must be >= 1, got {num_tasks}")
    token_shape, action_shape = tuple(int(d) for d in token_shape), tuple(int(d) for d in action_shape)
    if len(token_shape) != 2 or len(action_shape) != 2:
        raise ValueError(f"token_shape (L, C) and action_shape (T_a, D_a) must be 2-d, got {token_shape}, "
                         f"{action_shape}")
    n, r, i32 = capacity, max_rollouts, jnp.int32
    return ExperienceBank(
        keys=jnp.zeros((n, token_shape[1]), jnp.float32),
        tokens=jnp.zeros((n,) + token_shape, token_dtype),
        actions=jnp.zeros((n,) + action_shape, jnp.float32),
        executed=jnp.zeros((n,) + action_shape, jnp.float32),
        rollout_id=jnp.full((n,), -1, i32),
        step_idx=jnp.full((n,), -1, i32),
        successor=jnp.full((n,), -1, i32),
        valid=jnp.zeros((n,), bool),
        rollout_instruction=jnp.zeros((r, int(instruction_dim)), jnp.float32),
        rollout_length=jnp.zeros((r,), i32),
        rollout_success=jnp.zeros((r,), bool),
        rollout_task=jnp.full((r,), -1, i32),
        rollout_site=jnp.full((r,), -1, i32),
        rollout_valid=jnp.zeros((r,), bool),
        rollout_uid=jnp.full((r,), -1, i32),
        rollout_inserted=jnp.full((r,), -1, i32),
        task_seen=jnp.zeros((num_tasks,), i32),
        cursor=jnp.zeros((), i32),
        num_inserted=jnp.zeros((), i32),
        rng=jax.random.PRNGKey(seed),
        slot_len=capacity // max_rollouts,
        vol=None if vol is None else int(vol),
        retention=retention,
        num_tasks=num_tasks,
    )


def estimate_bytes(capacity: int, token_shape, action_shape, instruction_dim: int, max_rollouts: int,
                   token_dtype=jnp.float32, *, num_tasks: int = 1) -> int:
    """The bytes of the arrays ``create`` allocates for these arguments, exactly (the sum of their ``nbytes``),
    by arithmetic alone: nothing is allocated, so a bank that cannot fit can be refused before it is built. Per
    row: the key [C] float32, the tokens [L, C] ``token_dtype`` (these dominate), the base and executed actions
    [T_a, D_a] float32, three int32 fields and a bool; per slot: the instruction [D_l] float32, five int32 fields
    and two bools; then ``task_seen`` [num_tasks] int32, two int32 scalars and the PRNG key."""
    (tokens, channels), (action_tokens, action_dim) = (int(d) for d in token_shape), (int(d) for d in action_shape)
    i32, f32 = 4, 4
    row = (channels * f32 + tokens * channels * np.dtype(token_dtype).itemsize + 2 * action_tokens * action_dim * f32
           + 3 * i32 + 1)
    slot = int(instruction_dim) * f32 + 5 * i32 + 2
    key = jax.eval_shape(lambda: jax.random.PRNGKey(0))  # uint32[2] (threefry) or [4] (rbg): its shape only
    return int(capacity) * row + int(max_rollouts) * slot + int(num_tasks) * i32 + 2 * i32 + key.size * 4


# ----------------------------------------------------------------------------------------------------------
# Queries
# ----------------------------------------------------------------------------------------------------------


def successor_of(bank: ExperienceBank, rows) -> jax.Array:
    """Row of the next step of each row (any shape); -1 for the last step, invalid rows and row -1."""
    rows = jnp.asarray(rows, jnp.int32)
    safe = jnp.clip(rows, 0, bank.capacity - 1)
    ok = (rows >= 0) & (rows < bank.capacity) & bank.valid[safe]
    return jnp.where(ok, bank.successor[safe], -1)


def task_counts(bank: ExperienceBank) -> jax.Array:
    """Stored rollouts per task over all sites, ``[num_tasks]`` int32 (what the volume cap counts at one site)."""
    task = jnp.clip(bank.rollout_task, 0, bank.num_tasks - 1)
    return jnp.zeros((bank.num_tasks,), jnp.int32).at[task].add(bank.rollout_valid.astype(jnp.int32))


def num_rows(bank: ExperienceBank) -> jax.Array:
    """Number of stored steps (valid rows)."""
    return jnp.sum(bank.valid, dtype=jnp.int32)


def num_rollouts(bank: ExperienceBank) -> jax.Array:
    """Number of stored rollouts."""
    return jnp.sum(bank.rollout_valid, dtype=jnp.int32)


# ----------------------------------------------------------------------------------------------------------
# Appending (jittable)
# ----------------------------------------------------------------------------------------------------------


def _check_rollout(bank: ExperienceBank, tokens, latent_actions, instruction, executed) -> int:
    """Trace-time shape checks; returns the padded rollout length T."""
    t = tokens.shape[0]
    if tokens.shape[1:] != bank.token_shape:
        raise ValueError(f"tokens must be [T, {bank.token_shape}], got {tokens.shape}")
    for name, x in (("latent_actions", latent_actions), ("executed", executed)):
        if x.shape != (t,) + bank.action_shape:
            raise ValueError(f"{name} must be [{t}, {bank.action_shape}], got {x.shape}")
    if instruction.shape != (bank.instruction_dim,):
        raise ValueError(f"instruction must be [{bank.instruction_dim}], got {instruction.shape}")
    if t > bank.slot_len:
        raise ValueError(f"rollout of {t} steps does not fit a slot of {bank.slot_len} rows "
                         f"(capacity {bank.capacity} / max_rollouts {bank.max_rollouts})")
    return t


def _retention_victim(bank: ExperienceBank, pool, success, length, limit, offers, rng):
    """Slot a new rollout would replace among ``pool`` [R] and whether the retention rule admits it."""
    nonempty = jnp.any(pool)
    if bank.retention == "fifo":
        victim = jnp.argmin(jnp.where(pool, bank.rollout_inserted, _INT32_MAX))
        return victim, nonempty
    if bank.retention == "reservoir":  # Algorithm R: admit with prob limit / n, replace a uniform member
        key_admit, key_victim = jax.random.split(rng)
        admit = jax.random.uniform(key_admit) * offers.astype(jnp.float32) < limit
        victim = jnp.argmax(jnp.where(pool, jax.random.uniform(key_victim, pool.shape), -1.0))
        return victim, nonempty & admit
    # shortest_success: worst = failed before successful, then longest, then oldest.
    failed = pool & ~bank.rollout_success
    worst = jnp.where(jnp.any(failed), failed, pool)
    longest = worst & (bank.rollout_length == jnp.max(jnp.where(worst, bank.rollout_length, -1)))
    victim = jnp.argmin(jnp.where(longest, bank.rollout_inserted, _INT32_MAX))
    v_success, v_length = bank.rollout_success[victim], bank.rollout_length[victim]
    better = (success & ~v_success) | ((success == v_success) & (length <= v_length))
    return victim, nonempty & better


def _choose_slot(bank: ExperienceBank, task, site, success, length, task_seen, rng):
    """(slot, admitted, took_free_slot) for a rollout of ``task`` at ``site`` under the cap and retention rule: the
    cap counts the rollouts of that task at that site (each deployment keeps its own experience, Sec. 3.4)."""
    r = bank.max_rollouts
    same_task = bank.rollout_valid & (bank.rollout_task == task) & (bank.rollout_site == site)
    at_cap = jnp.bool_(False) if bank.vol is None else jnp.sum(same_task) >= bank.vol
    free = ~bank.rollout_valid
    order = (jnp.arange(r, dtype=jnp.int32) - bank.cursor) % r  # search free slots from the cursor
    free_slot = jnp.argmin(jnp.where(free, order, r))
    use_free = ~at_cap & jnp.any(free)
    pool = jnp.where(at_cap, same_task, bank.rollout_valid)  # per-task cap, else global eviction
    limit = jnp.where(at_cap, bank.vol or r, r)
    offers = jnp.where(at_cap, task_seen[task], jnp.sum(task_seen))
    victim, replace = _retention_victim(bank, pool, success, length, limit, offers, rng)
    slot = jnp.where(use_free, free_slot, victim).astype(jnp.int32)
    return slot, use_free | replace, use_free


def _put_block(array, block, start, admitted):
    """Write ``block`` ([slot_len, ...]) at row ``start`` if admitted (an in-place update under jit)."""
    old = jax.lax.dynamic_slice_in_dim(array, start, block.shape[0], axis=0)
    new = jnp.where(admitted, block.astype(array.dtype), old)
    return jax.lax.dynamic_update_slice_in_dim(array, new, start, axis=0)


def _write_slot(bank: ExperienceBank, slot, admitted, tokens, latent_actions, executed, instruction, success, task,
                site, length) -> ExperienceBank:
    """Overwrite every row of ``slot`` (steps < length live, the rest canonical empty) and its metadata."""
    s_len, t = bank.slot_len, tokens.shape[0]
    steps = jnp.arange(s_len, dtype=jnp.int32)
    live = steps < length
    start = slot * s_len
    rows = start + steps

    def rows_block(x):  # pad [T, ...] to [slot_len, ...] and zero the steps >= length
        x = jnp.pad(x, [(0, s_len - t)] + [(0, 0)] * (x.ndim - 1))
        return jnp.where(live.reshape((s_len,) + (1,) * (x.ndim - 1)), x, jnp.zeros((), x.dtype))

    uid = bank.num_inserted

    def put_slot(array, value):
        return array.at[slot].set(jnp.where(admitted, value, array[slot]))

    return bank.replace(
        keys=_put_block(bank.keys, rows_block(mean_max_key(tokens)), start, admitted),
        tokens=_put_block(bank.tokens, rows_block(tokens.astype(bank.tokens.dtype)), start, admitted),
        actions=_put_block(bank.actions, rows_block(latent_actions.astype(bank.actions.dtype)), start, admitted),
        executed=_put_block(bank.executed, rows_block(executed.astype(bank.executed.dtype)), start, admitted),
        rollout_id=_put_block(bank.rollout_id, jnp.where(live, uid, -1), start, admitted),
        step_idx=_put_block(bank.step_idx, jnp.where(live, steps, -1), start, admitted),
        successor=_put_block(bank.successor, jnp.where(steps + 1 < length, rows + 1, -1), start, admitted),
        valid=_put_block(bank.valid, live, start, admitted),
        rollout_instruction=put_slot(bank.rollout_instruction, instruction.astype(jnp.float32)),
        rollout_length=put_slot(bank.rollout_length, length),
        rollout_success=put_slot(bank.rollout_success, success),
        rollout_task=put_slot(bank.rollout_task, task),
        rollout_site=put_slot(bank.rollout_site, site),
        rollout_valid=put_slot(bank.rollout_valid, jnp.bool_(True)),
        rollout_uid=put_slot(bank.rollout_uid, uid),
        rollout_inserted=put_slot(bank.rollout_inserted, uid),
        num_inserted=uid + admitted.astype(jnp.int32),
    )


def append_rollout_info(bank: ExperienceBank, tokens, latent_actions, instruction, success, task_id,
                        length=None, *, executed=None, site=0):
    """Offer one rollout to the bank (Sec. 3.4: insert after each episode). Returns (bank, admitted, slot).

    ``tokens [T, L, C]``, ``latent_actions [T, T_a, D_a]`` (the base actions a^(0)), ``instruction [D_l]``;
    ``length`` (dynamic, default T, clipped to [0, T]) is the number of valid steps; length 0 offers nothing
    and leaves the bank unchanged. ``executed [T, T_a, D_a]``: the latent actions executed, a^(0) + Delta a
    (None: ``latent_actions``); ``site``: the int32 deployment site it was collected at. Keys are the
    mean-max keys of the tokens (Eq. 1-2). ``slot`` is -1 when not admitted. ``task_id`` is clipped to
    [0, num_tasks); the cap counts the rollouts of the task at the same site (reservoir sampling's offers are
    counted per task). T > slot_len raises ValueError at trace time.
    """
    tokens, latent_actions = jnp.asarray(tokens), jnp.asarray(latent_actions)
    executed = latent_actions if executed is None else jnp.asarray(executed)
    instruction = jnp.asarray(instruction)
    t = _check_rollout(bank, tokens, latent_actions, instruction, executed)
    length = jnp.clip(jnp.asarray(t if length is None else length, jnp.int32), 0, t)
    task = jnp.clip(jnp.asarray(task_id, jnp.int32), 0, bank.num_tasks - 1)
    success = jnp.asarray(success, bool)
    offered = length > 0
    task_seen = bank.task_seen.at[task].add(offered.astype(jnp.int32))
    rng, draw = jax.random.split(bank.rng)
    site = jnp.asarray(site, jnp.int32)
    slot, admitted, took_free = _choose_slot(bank, task, site, success, length, task_seen, draw)
    admitted = admitted & offered
    cursor = jnp.where(admitted & took_free, (slot + 1) % bank.max_rollouts, bank.cursor)
    if bank.retention == "reservoir":  # the key advances once per offer
        rng = jnp.where(offered, rng, bank.rng)
    else:
        rng = bank.rng
    bank = _write_slot(bank, slot, admitted, tokens, latent_actions, executed, instruction, success, task, site,
                       length)
    bank = bank.replace(task_seen=task_seen, cursor=cursor.astype(jnp.int32), rng=rng)
    return bank, admitted, jnp.where(admitted, slot, -1)


def append_rollout(bank: ExperienceBank, tokens, latent_actions, instruction, success, task_id,
                   length=None, *, executed=None, site=0) -> ExperienceBank:
    """``append_rollout_info`` without the admission info."""
    return append_rollout_info(bank, tokens, latent_actions, instruction, success, task_id, length,
                               executed=executed, site=site)[0]


def append_rollouts_info(bank: ExperienceBank, tokens, latent_actions, instructions, success, task_ids,
                         lengths, admit=None, *, executed=None, sites=None):
    """Offer a padded batch of B rollouts, in order (a ``lax.scan`` of ``append_rollout_info``).

    ``tokens [B, T, L, C]``, ``latent_actions [B, T, T_a, D_a]``, ``instructions [B, D_l]``, ``success``,
    ``task_ids``, ``lengths`` ``[B]``; ``admit`` an optional [B] bool mask (False = not offered, e.g. the
    success-only growth at evaluation, Sec. 3.4); ``executed [B, T, T_a, D_a]`` the executed latent actions
    (None: ``latent_actions``), ``sites [B]`` int32 deployment sites (None: all 0). Returns
    (bank, admitted [B], slots [B]).
    """
    lengths = jnp.asarray(lengths, jnp.int32)
    if admit is not None:
        lengths = jnp.where(jnp.asarray(admit, bool), lengths, 0)
    latent_actions = jnp.asarray(latent_actions)
    executed = latent_actions if executed is None else jnp.asarray(executed)
    sites = jnp.zeros(lengths.shape, jnp.int32) if sites is None else jnp.asarray(sites, jnp.int32)

    def step(b, x):
        *args, ex, site = x
        b, admitted, slot = append_rollout_info(b, *args, executed=ex, site=site)
        return b, (admitted, slot)

    xs = (jnp.asarray(tokens), latent_actions, jnp.asarray(instructions), jnp.asarray(success, bool),
          jnp.asarray(task_ids, jnp.int32), lengths, executed, sites)
    bank, (admitted, slots) = jax.lax.scan(step, bank, xs)
    return bank, admitted, slots


def append_rollouts(bank: ExperienceBank, tokens, latent_actions, instructions, success, task_ids, lengths,
                    admit=None, *, executed=None, sites=None) -> ExperienceBank:
    """``append_rollouts_info`` without the admission info."""
    return append_rollouts_info(bank, tokens, latent_actions, instructions, success, task_ids, lengths,
                                admit, executed=executed, sites=sites)[0]


# ----------------------------------------------------------------------------------------------------------
# Save / load (host side, NumPy): the paper's layout (App. B.1)
# ----------------------------------------------------------------------------------------------------------
#
#   meta.json        format, version, sizes, shapes, dtypes, vol, retention, cursor, counters, rng key data
#   steps.jsonl      one line per stored step: {"rollout_id", "step_idx", "task", "file", "row"}
#   keys.npy         [num_rows, C]        \
#   tokens.npy       [num_rows, L, C]      }  row-aligned: row r of each holds the step whose line says "row": r
#   actions.npy      [num_rows, T_a, D_a]  }  row-aligned: row r of each holds the step whose line says "row": r
#   executed.npy     [num_rows, T_a, D_a] /   ("file" names the feature file, tokens.npy)
#   rollouts.jsonl   one line per stored rollout: {"uid", "slot", "task", "site", "success", "length",
#                    "inserted", "instruction_row"}
#   instructions.npy [num_rollouts, D_l]
#
# Steps are written grouped by rollout in insertion order. Derived fields (valid, successor, rollout_valid)
# are rebuilt on load; empty rows and slots get the canonical empty values, so save -> load is exact.
# Version 1 (before deployment sites) had no executed.npy and no "site": it loads with executed = actions
# and site 0.

FORMAT = "efn_jax.bank"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
META_FILE, STEPS_FILE, ROLLOUTS_FILE = "meta.json", "steps.jsonl", "rollouts.jsonl"
ROW_FILES = {"keys": "keys.npy", "tokens": "tokens.npy", "actions": "actions.npy", "executed": "executed.npy"}
INSTRUCTIONS_FILE = "instructions.npy"
FEATURE_FILE = ROW_FILES["tokens"]
_STEP_FIELDS = ("rollout_id", "step_idx", "task", "row")
_ROLLOUT_FIELDS = ("uid", "slot", "task", "site", "length", "inserted", "instruction_row")
_ADDED_IN_V2 = ("executed", "site")  # row file / rollout field absent from version 1


def _since(names, version: int) -> tuple:
    """The row files or rollout fields of ``names`` that a bank of format ``version`` stores."""
    return tuple(n for n in names if version >= 2 or n not in _ADDED_IN_V2)
_CHUNK_BYTES = 1 << 26


def _storage_dtype(dtype: np.dtype) -> np.dtype:
    """``.npy`` cannot describe ml_dtypes (bfloat16, float8): store their bits as unsigned ints."""
    dtype = np.dtype(dtype)
    return np.dtype(f"<u{dtype.itemsize}") if dtype.kind == "V" else dtype


def _chunk_rows(array) -> int:
    """Rows moved per device<->host transfer: about 64 MB, at most the whole array (one shape per bank)."""
    row_bytes = max(1, int(np.prod(array.shape[1:])) * array.dtype.itemsize)
    return max(1, min(array.shape[0], _CHUNK_BYTES // row_bytes))


@jax.jit
def _gather_rows(array, rows):
    return jnp.take(array, rows, axis=0, mode="clip")


@functools.partial(jax.jit, donate_argnums=0)
def _scatter_rows(array, rows, values):
    return array.at[rows].set(values, mode="drop")  # rows >= len(array) (padding) are dropped


def _padded(index: np.ndarray, size: int, fill: int) -> np.ndarray:
    return np.concatenate([index, np.full(size - len(index), fill, index.dtype)]).astype(np.int32)


def _write_rows(path: str, array, rows: np.ndarray) -> None:
    """Write ``array[rows]`` to a ``.npy`` chunk by chunk (no full host copy of a device bank)."""
    store = _storage_dtype(array.dtype)
    out = np.lib.format.open_memmap(path, mode="w+", dtype=store, shape=(len(rows),) + tuple(array.shape[1:]))
    step = _chunk_rows(array)
    for i in range(0, len(rows), step):
        index = rows[i:i + step]
        values = np.asarray(_gather_rows(array, _padded(index, step, 0)))[:len(index)]
        out[i:i + len(index)] = values.view(store)
    out.flush()
    del out


def _write_jsonl(path: str, records) -> None:
    with open(path, "w") as f:
        for record in records:
            f.write(json.dumps(record, separators=(",", ":")) + "\n")


def stored_rollouts(bank: ExperienceBank):
    """Host-side (slots in insertion order, their lengths) of the stored rollouts."""
    slots = np.flatnonzero(np.asarray(bank.rollout_valid))
    slots = slots[np.argsort(np.asarray(bank.rollout_inserted)[slots], kind="stable")]
    return slots, np.asarray(bank.rollout_length)[slots]


def _stored_layout(bank: ExperienceBank):
    """(slots in insertion order, their lengths, rows grouped by rollout) of the stored rollouts."""
    slots, lengths = stored_rollouts(bank)
    rows = [s * bank.slot_len + np.arange(n) for s, n in zip(slots, lengths)]
    rows = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0,), np.int64)
    return slots, lengths, rows


def _meta(bank: ExperienceBank, n_rows: int, n_rollouts: int) -> dict:
    return {
        "format": FORMAT, "version": FORMAT_VERSION,
        "capacity": bank.capacity, "max_rollouts": bank.max_rollouts, "slot_len": bank.slot_len,
        "token_shape": list(bank.token_shape), "action_shape": list(bank.action_shape),
        "instruction_dim": bank.instruction_dim,
        "dtypes": {"keys": str(bank.keys.dtype), "tokens": str(bank.tokens.dtype),
                   "actions": str(bank.actions.dtype), "executed": str(bank.executed.dtype),
                   "instructions": str(bank.rollout_instruction.dtype)},
        "vol": bank.vol, "retention": bank.retention, "num_tasks": bank.num_tasks,
        "cursor": int(bank.cursor), "num_inserted": int(bank.num_inserted),
        "task_seen": [int(x) for x in np.asarray(bank.task_seen)],
        "rng": [int(x) for x in np.asarray(bank.rng).reshape(-1)],
        "num_rows": n_rows, "num_rollouts": n_rollouts,
        "files": {**ROW_FILES, "steps": STEPS_FILE, "rollouts": ROLLOUTS_FILE, "instructions": INSTRUCTIONS_FILE},
    }


def _replace_dir(tmp: str, directory: str) -> None:
    """Move the finished ``tmp`` onto ``directory``; an existing bank is swapped out, then removed."""
    old = None
    if os.path.lexists(directory):
        old = tempfile.mkdtemp(prefix=f".{os.path.basename(directory)}.old-", dir=os.path.dirname(directory))
        os.rmdir(old)
        os.rename(directory, old)
    try:
        os.rename(tmp, directory)
    except BaseException:
        if old is not None:
            os.rename(old, directory)
        raise
    if old is not None and os.path.isdir(old) and not os.path.islink(old):
        shutil.rmtree(old, ignore_errors=True)
    elif old is not None:
        os.remove(old)


def _write_files(bank: ExperienceBank, out: str) -> None:
    """All files of the layout above into the directory ``out``, ``meta.json`` last."""
    slots, lengths, rows = _stored_layout(bank)
    for name, file in ROW_FILES.items():
        _write_rows(os.path.join(out, file), getattr(bank, name), rows)
    _write_rows(os.path.join(out, INSTRUCTIONS_FILE), bank.rollout_instruction, slots)
    per_slot = {k: np.asarray(getattr(bank, "rollout_" + k))[slots]
                for k in ("uid", "task", "site", "success", "inserted")}
    _write_jsonl(os.path.join(out, ROLLOUTS_FILE), (
        {"uid": int(per_slot["uid"][i]), "slot": int(slots[i]), "task": int(per_slot["task"][i]),
         "site": int(per_slot["site"][i]), "success": bool(per_slot["success"][i]), "length": int(lengths[i]),
         "inserted": int(per_slot["inserted"][i]), "instruction_row": i} for i in range(len(slots))))
    step_uid, step_task = np.repeat(per_slot["uid"], lengths), np.repeat(per_slot["task"], lengths)
    step_idx = rows - np.repeat(slots * bank.slot_len, lengths)
    _write_jsonl(os.path.join(out, STEPS_FILE), (
        {"rollout_id": int(step_uid[i]), "step_idx": int(step_idx[i]), "task": int(step_task[i]),
         "file": FEATURE_FILE, "row": i} for i in range(len(rows))))
    with open(os.path.join(out, META_FILE), "w") as f:
        json.dump(_meta(bank, len(rows), len(slots)), f, indent=1)
        f.write("\n")


def save(bank: ExperienceBank, directory) -> None:
    """Write the bank to ``directory`` in the paper's layout (App. B.1), atomically: everything is written to
    a temporary sibling directory, then renamed into place (an interrupted save leaves the old bank)."""
    directory = os.path.abspath(os.fspath(directory))
    parent = os.path.dirname(directory)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(directory)}.tmp-", dir=parent)
    try:
        _write_files(bank, tmp)
        _replace_dir(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --- load: validation helpers ------------------------------------------------------------------------------


def _fail(file: str, what: str):
    raise BankFormatError(f"{file}: {what}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _read_meta(directory: str) -> dict:
    path = os.path.join(directory, META_FILE)
    if not os.path.isfile(path):
        _fail(META_FILE, f"missing in {directory!r} (not a saved bank, or an interrupted save)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        _fail(META_FILE, f"malformed JSON ({e})")
    if not isinstance(meta, dict):
        _fail(META_FILE, "is not a JSON object")
    if meta.get("format") != FORMAT:
        _fail(META_FILE, f"format is {meta.get('format')!r}, expected {FORMAT!r}")
    if not _is_int(meta.get("version")) or meta["version"] not in READ_VERSIONS:
        _fail(META_FILE, f"unsupported format version {meta.get('version')!r} (this code reads versions "
                         f"{', '.join(map(str, READ_VERSIONS))})")
    ints = ("capacity", "max_rollouts", "slot_len", "instruction_dim", "num_tasks", "cursor", "num_inserted",
            "num_rows", "num_rollouts")
    for key in ints:
        if not _is_int(meta.get(key)) or not 0 <= meta[key] < 2 ** 31:
            _fail(META_FILE, f"field {key!r} must be a non-negative int32, got {meta.get(key)!r}")
    _check_meta_consistency(meta)
    return meta


def _check_meta_consistency(meta: dict) -> None:
    def need(cond, what):
        if not cond:
            _fail(META_FILE, what)

    need(meta["max_rollouts"] > 0 and meta["capacity"] == meta["max_rollouts"] * meta["slot_len"],
         "capacity != max_rollouts * slot_len")
    need(meta.get("retention") in RETENTIONS, f"unknown retention {meta.get('retention')!r}")
    need(meta.get("vol") is None or (_is_int(meta["vol"]) and meta["vol"] >= 1), "vol must be null or >= 1")
    need(meta["num_tasks"] >= 1, "num_tasks must be >= 1")
    need(meta["cursor"] < meta["max_rollouts"], "cursor out of range")
    for key in ("token_shape", "action_shape"):
        shape = meta.get(key)
        need(isinstance(shape, list) and len(shape) == 2 and all(_is_int(d) and d > 0 for d in shape),
             f"{key} must be a list of two positive integers")
    seen = meta.get("task_seen")
    need(isinstance(seen, list) and len(seen) == meta["num_tasks"] and all(_is_int(x) and x >= 0 for x in seen),
         "task_seen must list num_tasks non-negative integers")
    rng, words = meta.get("rng"), int(np.prod(jax.random.PRNGKey(0).shape))
    need(isinstance(rng, list) and len(rng) == words and all(_is_int(x) and 0 <= x < 2 ** 32 for x in rng),
         f"rng must be a list of {words} uint32 key words")
    dtypes = meta.get("dtypes")
    floats = _since(("keys", "actions", "executed", "instructions"), meta["version"])
    need(isinstance(dtypes, dict) and isinstance(dtypes.get("tokens"), str)
         and all(dtypes.get(k) == "float32" for k in floats),
         f"dtypes must name the tokens dtype; {', '.join(floats)} are float32")
    need(meta["num_rows"] <= meta["capacity"], "num_rows exceeds capacity")
    need(meta["num_rollouts"] <= meta["max_rollouts"], "num_rollouts exceeds max_rollouts")


def _read_array(directory: str, file: str, shape: tuple, dtype_name: str) -> np.ndarray:
    """Memory-map a ``.npy`` after checking its header (shape, dtype) and its size against the header."""
    path = os.path.join(directory, file)
    if not os.path.isfile(path):
        _fail(file, "missing")
    try:
        dtype = np.dtype(jnp.dtype(dtype_name))
    except TypeError:
        _fail(META_FILE, f"unknown dtype {dtype_name!r} for {file}")
    store = _storage_dtype(dtype)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read_header is None:
                raise ValueError(f"unsupported .npy version {version}")
            got_shape, fortran, got_dtype = read_header(f)
            offset = f.tell()
    except Exception as e:  # noqa: BLE001 - any header problem is a format error
        _fail(file, f"not a readable .npy file ({e})")
    if tuple(got_shape) != tuple(shape):
        _fail(file, f"shape {tuple(got_shape)} does not match {tuple(shape)} expected from {META_FILE}")
    if got_dtype != store or fortran:
        _fail(file, f"dtype {got_dtype}{' (Fortran order)' if fortran else ''} does not match {store} "
                    f"(stored for {dtype_name})")
    expected = offset + int(np.prod(shape)) * store.itemsize
    if os.path.getsize(path) != expected:
        _fail(file, f"size {os.path.getsize(path)} bytes, expected {expected} (truncated or padded)")
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    return np.load(path, mmap_mode="r").view(dtype)


def _read_jsonl(directory: str, file: str, int_fields, count: int, extra) -> dict:
    """Parse a JSONL file into int64 columns; ``extra(record, line_no)`` checks non-integer fields."""
    path = os.path.join(directory, file)
    if not os.path.isfile(path):
        _fail(file, "missing")
    with open(path, "rb") as f:
        data = f.read()
    if data and not data.endswith(b"\n"):
        last = data.count(b"\n") + 1
        _fail(file, f"line {last} is truncated (no final newline)")
    lines = data.split(b"\n")[:-1] if data else []
    if len(lines) != count:
        _fail(file, f"has {len(lines)} lines, {META_FILE} says {count}")
    columns = {k: np.zeros((count,), np.int64) for k in int_fields}
    for i, line in enumerate(lines):
        try:
            record = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            _fail(file, f"line {i + 1} is not valid JSON ({e})")
        if not isinstance(record, dict):
            _fail(file, f"line {i + 1} is not a JSON object")
        for k in int_fields:
            if not _is_int(record.get(k)) or abs(record[k]) >= 2 ** 62:
                _fail(file, f"line {i + 1}: field {k!r} must be an integer, got {record.get(k)!r}")
            columns[k][i] = record[k]
        extra(record, i + 1)
    return columns


def _check_range(file: str, name: str, values: np.ndarray, lo: int, hi: int) -> None:
    bad = np.flatnonzero((values < lo) | (values >= hi))
    if bad.size:
        i = int(bad[0])
        _fail(file, f"line {i + 1}: {name} {int(values[i])} out of range [{lo}, {hi})")


def _check_unique(file: str, name: str, values: np.ndarray) -> None:
    order = np.argsort(values, kind="stable")
    repeats = order[1:][values[order][1:] == values[order][:-1]]
    if repeats.size:
        _fail(file, f"line {int(repeats.min()) + 1} repeats the {name} of an earlier line")


def _read_rollouts(directory: str, meta: dict) -> dict:
    success = np.zeros((meta["num_rollouts"],), bool)

    def extra(record, line):
        if not isinstance(record.get("success"), bool):
            _fail(ROLLOUTS_FILE, f"line {line}: field 'success' must be true/false, got {record.get('success')!r}")
        success[line - 1] = record["success"]

    fields = _since(_ROLLOUT_FIELDS, meta["version"])
    cols = _read_jsonl(directory, ROLLOUTS_FILE, fields, meta["num_rollouts"], extra)
    cols["success"] = success
    cols.setdefault("site", np.zeros((meta["num_rollouts"],), np.int64))  # version 1: one fixed scene
    f, n = ROLLOUTS_FILE, meta["num_rollouts"]
    _check_range(f, "slot", cols["slot"], 0, meta["max_rollouts"])
    _check_range(f, "task", cols["task"], 0, meta["num_tasks"])
    _check_range(f, "site", cols["site"], -2 ** 31, 2 ** 31)
    _check_range(f, "length", cols["length"], 1, meta["slot_len"] + 1)
    _check_range(f, "uid", cols["uid"], 0, meta["num_inserted"])
    _check_range(f, "inserted", cols["inserted"], 0, meta["num_inserted"])
    _check_range(f, "instruction_row", cols["instruction_row"], 0, n)
    for name in ("slot", "uid", "inserted", "instruction_row"):
        _check_unique(f, name, cols[name])
    if int(cols["length"].sum()) != meta["num_rows"]:
        _fail(f, f"rollout lengths sum to {int(cols['length'].sum())}, {META_FILE} says {meta['num_rows']} steps")
    return cols


def _read_steps(directory: str, meta: dict, rollouts: dict) -> dict:
    def extra(record, line):
        if record.get("file") != FEATURE_FILE:
            _fail(STEPS_FILE, f"line {line}: field 'file' is {record.get('file')!r}, expected {FEATURE_FILE!r}")

    cols = _read_jsonl(directory, STEPS_FILE, _STEP_FIELDS, meta["num_rows"], extra)
    f = STEPS_FILE
    cols["dest"] = np.zeros((0,), np.int64)
    if meta["num_rows"] == 0:  # then there are no rollouts either (lengths >= 1 sum to num_rows)
        return cols
    _check_range(f, "row", cols["row"], 0, meta["num_rows"])
    _check_unique(f, "row", cols["row"])
    order = np.argsort(rollouts["uid"])
    pos = np.clip(np.searchsorted(rollouts["uid"][order], cols["rollout_id"]), 0, len(order) - 1)
    index = order[pos]  # rollout of each step
    known = rollouts["uid"][index] == cols["rollout_id"]
    if not np.all(known):
        i = int(np.argmin(known))
        _fail(f, f"line {i + 1}: rollout_id {int(cols['rollout_id'][i])} is not in {ROLLOUTS_FILE}")
    bad = np.flatnonzero(rollouts["task"][index] != cols["task"])
    if bad.size:
        i = int(bad[0])
        _fail(f, f"line {i + 1}: task {int(cols['task'][i])} differs from its rollout's task in {ROLLOUTS_FILE}")
    bad = np.flatnonzero((cols["step_idx"] < 0) | (cols["step_idx"] >= rollouts["length"][index]))
    if bad.size:
        i = int(bad[0])
        _fail(f, f"line {i + 1}: step_idx {int(cols['step_idx'][i])} out of range for its rollout's length")
    _check_unique(f, "(rollout_id, step_idx)", cols["rollout_id"] * meta["slot_len"] + cols["step_idx"])
    cols["dest"] = rollouts["slot"][index] * meta["slot_len"] + cols["step_idx"]
    return cols


def _device_rows(capacity: int, dest: np.ndarray, source: np.ndarray, src_rows: np.ndarray) -> jax.Array:
    """A zero ``[capacity, ...]`` device array with ``source[src_rows]`` scattered to rows ``dest``, filled
    chunk by chunk in place (host memory: one chunk; the file is memory-mapped)."""
    full = jnp.zeros((capacity,) + source.shape[1:], source.dtype)
    step = _chunk_rows(full)
    for i in range(0, len(dest), step):
        values = np.zeros((step,) + source.shape[1:], source.dtype)
        values[:len(dest[i:i + step])] = source[src_rows[i:i + step]]
        full = _scatter_rows(full, _padded(dest[i:i + step], step, capacity), values)
    return full


def load(directory) -> ExperienceBank:
    """Read a bank written by ``save``. Every file is validated (presence, shapes, dtypes, sizes, JSON lines,
    ranges, counts); any problem raises ``BankFormatError`` naming the file, never a partial bank."""
    directory = os.fspath(directory)
    meta = _read_meta(directory)
    n_rows, n_roll, d = meta["num_rows"], meta["num_rollouts"], meta["dtypes"]
    token_shape, action_shape = tuple(meta["token_shape"]), tuple(meta["action_shape"])
    row_shapes = {"keys": (token_shape[1],), "tokens": token_shape, "actions": action_shape,
                  "executed": action_shape}
    arrays = {name: _read_array(directory, ROW_FILES[name], (n_rows,) + row_shapes[name], d[name])
              for name in _since(ROW_FILES, meta["version"])}
    arrays.setdefault("executed", arrays["actions"])  # version 1: executed = actions
    instructions = _read_array(directory, INSTRUCTIONS_FILE, (n_roll, meta["instruction_dim"]), d["instructions"])
    rollouts = _read_rollouts(directory, meta)
    steps = _read_steps(directory, meta, rollouts)
    return _assemble(meta, arrays, instructions, rollouts, steps)


def _row_columns(meta: dict, rollouts: dict, steps: dict) -> dict:
    """Per-row ids, step indices, successors (Sec. 3.2: step t+1 of the same rollout, -1 at the end), valid."""
    n, dest = meta["capacity"], steps["dest"]
    length_of_slot = np.zeros(meta["max_rollouts"], np.int64)
    length_of_slot[rollouts["slot"]] = rollouts["length"]
    cols = {"rollout_id": np.full(n, -1, np.int32), "step_idx": np.full(n, -1, np.int32),
            "successor": np.full(n, -1, np.int32), "valid": np.zeros(n, bool)}
    cols["rollout_id"][dest] = steps["rollout_id"]
    cols["step_idx"][dest] = steps["step_idx"]
    has_next = steps["step_idx"] + 1 < length_of_slot[dest // meta["slot_len"]]
    cols["successor"][dest] = np.where(has_next, dest + 1, -1)
    cols["valid"][dest] = True
    return cols


def _slot_columns(meta: dict, instructions: np.ndarray, rollouts: dict) -> dict:
    """Per-slot rollout metadata; empty slots get the canonical empty values of ``create``."""
    r, slots = meta["max_rollouts"], rollouts["slot"]
    cols = {"rollout_instruction": np.zeros((r,) + instructions.shape[1:], instructions.dtype),
            "rollout_length": np.zeros(r, np.int32), "rollout_success": np.zeros(r, bool),
            "rollout_task": np.full(r, -1, np.int32), "rollout_site": np.full(r, -1, np.int32),
            "rollout_valid": np.zeros(r, bool),
            "rollout_uid": np.full(r, -1, np.int32), "rollout_inserted": np.full(r, -1, np.int32)}
    cols["rollout_instruction"][slots] = instructions[rollouts["instruction_row"]]
    for name in ("length", "success", "task", "site", "uid", "inserted"):
        cols["rollout_" + name][slots] = rollouts[name]
    cols["rollout_valid"][slots] = True
    return cols


def _assemble(meta, arrays, instructions, rollouts, steps) -> ExperienceBank:
    """Build the full-capacity bank from validated columns."""
    features = {name: _device_rows(meta["capacity"], steps["dest"], source, steps["row"])
                for name, source in arrays.items()}
    columns = {**_row_columns(meta, rollouts, steps), **_slot_columns(meta, instructions, rollouts)}
    return ExperienceBank(
        **features, **{k: jnp.asarray(v) for k, v in columns.items()},
        task_seen=jnp.asarray(np.asarray(meta["task_seen"], np.int32)),
        cursor=jnp.asarray(meta["cursor"], jnp.int32),
        num_inserted=jnp.asarray(meta["num_inserted"], jnp.int32),
        rng=jnp.asarray(np.asarray(meta["rng"], np.uint32)),
        slot_len=meta["slot_len"], vol=meta["vol"], retention=meta["retention"], num_tasks=meta["num_tasks"],
    )
