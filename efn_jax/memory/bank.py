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
False), so ``bank_io.save``/``load`` round-trips exactly.

The jitted functions are pure; to update a large bank in place, jit them with ``donate_argnums=0``.
``efn_jax.memory.bank_io`` saves and loads a bank in the paper's layout: one JSON line per step (App. B.1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from efn_jax.memory.keys import mean_max_key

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


def stored_rollouts(bank: ExperienceBank):
    """Host-side (slots in insertion order, their lengths) of the stored rollouts."""
    slots = np.flatnonzero(np.asarray(bank.rollout_valid))
    slots = slots[np.argsort(np.asarray(bank.rollout_inserted)[slots], kind="stable")]
    return slots, np.asarray(bank.rollout_length)[slots]
