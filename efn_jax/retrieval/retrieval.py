"""Retrieval (Sec. 3.2, 3.4): instruction filter, efficiency prior, top-k, softmax sampling.

All queries are scored at once: one [Q, C] @ [C, N] matmul (bank-dtype inputs, float32 accumulation) with the
instruction filter and the efficiency prior broadcast from per-(query, rollout) terms, so XLA fuses them into
the reduction that follows. The shortlist is the exact two-stage top-k of ``efn_jax.retrieval.topk`` (``impl``
"two_stage", the default); "plain" runs ``lax.top_k`` over all N rows of the same scores, "vmap" is the
per-query path this module had before (``candidate_scores`` + ``lax.top_k`` under vmap): these three compute
the same score bits and return the same rows, order and probabilities. "pallas" fuses the score matmul with
the block maxima in a GPU kernel (``efn_jax.retrieval.kernels``) so the [Q, N] scores never reach memory, and rescores
the surviving rows with XLA; its dot products round differently in the last bit, so only rows whose scores
tie within float32 rounding (not exact ties) may be ordered differently. Off a GPU "pallas" runs
"two_stage"; "pallas_interpret" runs the kernel in interpret mode (CPU tests).

Deployment sites: with ``site`` (one int32 per query) only the rollouts collected at the query's site are
candidates, and that restriction comes first, before the instruction filter's top-n and the reference length
L-bar: a bank of many sites answers each query exactly as the bank of that query's site alone would.

The settings, ``RetrievalConfig``, are a config section (``efn_jax.config``), importable from here too.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from efn_jax.config import EXACT_MATCH, RetrievalConfig
from efn_jax.memory.bank import ExperienceBank
from efn_jax.retrieval import topk


class Retrieved(NamedTuple):
    """One retrieval per query (leading dims of the query). When ``valid`` is False (empty bank or no
    candidate) ``row`` and ``successor`` are 0 and every probability is 0, so gathers stay in range."""

    row: jax.Array  # [...] int32 chosen bank row
    successor: jax.Array  # [...] int32 its successor row (the target F-hat-plus)
    prob: jax.Array  # [...] float32 probability the chosen row had
    topk_rows: jax.Array  # [..., k] int32 shortlist N_k, best first
    topk_probs: jax.Array  # [..., k] float32 softmax(score / tau) over the shortlist
    topk_scores: jax.Array  # [..., k] float32 combined scores s-tilde (-inf where no candidate)
    valid: jax.Array  # [...] bool


def _unit(x, eps=1e-6):
    x = jnp.asarray(x, jnp.float32)
    return x / (jnp.linalg.norm(x, axis=-1, keepdims=True) + eps)


TIE_BREAK = 1e-4  # far below the cosine gaps between different instructions, far above float32 rounding


def site_rollouts(bank: ExperienceBank, site=None):
    """[R] bool: the stored rollouts a query may draw on, those collected at deployment ``site`` (an int32
    scalar; None: every stored rollout)."""
    if site is None:
        return bank.rollout_valid
    return bank.rollout_valid & (bank.rollout_site == jnp.asarray(site, jnp.int32))


def instruction_filter(bank: ExperienceBank, instruction, top_n: int, site=None):
    """R_n (Sec. 3.4): a [R] mask of the ``top_n`` stored rollouts with the highest cos(l*, l_tau), counted among
    the rollouts of ``site`` (``site_rollouts``) when one is given.

    Rollouts of one task share one embedding and so tie exactly; ties go to successful, then shorter rollouts
    (the efficiency the paper prefers) instead of to the lowest slots, so rollouts grown at deployment
    compete with the offline ones."""
    cos = _unit(bank.rollout_instruction) @ _unit(instruction)
    shortness = 1.0 - bank.rollout_length.astype(jnp.float32) / bank.slot_len
    cos = cos + TIE_BREAK * (0.5 * bank.rollout_success.astype(jnp.float32) + 0.5 * shortness)
    cos = jnp.where(site_rollouts(bank, site), cos, -jnp.inf)
    n = min(top_n, bank.max_rollouts)
    best, slots = topk.top_k(cos, n)
    return jnp.zeros(bank.max_rollouts, bool).at[slots].set(jnp.isfinite(best))


def retrievable_rows(bank: ExperienceBank) -> jax.Array:
    """[N] bool: the rows retrieval may return, stored steps with a successor (the reward's target is the next
    state of the retrieved step, Sec. 3.3)."""
    return bank.valid & (bank.successor >= 0)


def reference_length(lengths, ok, axis=None):
    """L-bar of the efficiency prior: the mean length of the rollouts that pass the instruction filter (``ok``),
    at least 1 (Sec. 3.4). ``axis``: reduce along it and keep it (one L-bar per query), else over everything."""
    keep = axis is not None
    total = jnp.sum(jnp.where(ok, lengths, 0.0), axis=axis, keepdims=keep)
    return jnp.maximum(total / jnp.maximum(jnp.sum(ok, axis=axis, keepdims=keep), 1), 1.0)


def efficiency_prior(lengths, ref_length, beta: float):
    """g(L) = exp(-beta L / L-bar) in (0, 1], decreasing in the rollout length (Sec. 3.4)."""
    return jnp.exp(-beta * lengths.astype(jnp.float32) / ref_length)


def _combine(lam, cos, prior):
    """lam * cos + prior with the product rounded on its own. XLA fuses a score expression differently for
    each consumer and may contract a*b+c into one FMA in one fusion and not in another (seen on CPU), which
    would make the block maxima and the rescored rows of the two-stage top-k differ in the last bit; the max
    with a constant below every score is an identity that no compiler contracts through."""
    return jnp.maximum(lam * cos, -1e30) + prior


def same_instruction(bank: ExperienceBank, instruction, site=None):
    """[R] bool: the stored rollouts (of ``site``, when given) whose instruction is the query's, cos(l*, l_tau) >=
    1 - EXACT_MATCH: the exact task match, however many rollouts the bank holds."""
    cos = _unit(bank.rollout_instruction) @ _unit(instruction)
    return site_rollouts(bank, site) & (cos >= 1.0 - EXACT_MATCH)


def candidate_rollouts(bank: ExperienceBank, instruction, config: RetrievalConfig, site=None):
    """[R] bool: the rollouts one query's candidates come from, the instruction filter R_n (Sec. 3.4) if
    enabled (``task_match``: the top-n, or the exact instruction), else every stored rollout; only ``site``'s when
    given (applied before the filter)."""
    if not config.use_instruction_filter:
        return site_rollouts(bank, site)
    if config.task_match == "exact":
        return same_instruction(bank, instruction, site)
    return instruction_filter(bank, instruction, config.top_n_rollouts, site)


def candidate_scores(bank: ExperienceBank, query_key, instruction, config: RetrievalConfig, site=None,
                     ref_length=None):
    """s-tilde_i = lam cos(q, k_i) + (1 - lam) g(L_rho(i)) over all rows, -inf where row i is no candidate
    (empty, no successor, outside the instruction filter or, given ``site``, collected elsewhere), with L-bar
    ``ref_length`` when given (an array: one computed over more rollouts than ``bank`` holds), else
    ``config.ref_length`` or the mean over the candidate rollouts (Sec. 3.4). ``[C], [D_l] -> [N]``."""
    slots = jnp.arange(bank.capacity) // bank.slot_len
    rollout_ok = candidate_rollouts(bank, instruction, config, site)
    candidate = retrievable_rows(bank) & rollout_ok[slots]
    cos = jnp.dot(bank.keys, _unit(query_key).astype(bank.keys.dtype), preferred_element_type=jnp.float32)
    if config.use_efficiency_prior:
        lengths = bank.rollout_length.astype(jnp.float32)
        if ref_length is None:
            ref_length = reference_length(lengths, rollout_ok) if config.ref_length is None else config.ref_length
        prior = (1.0 - config.lam) * efficiency_prior(lengths, ref_length, config.beta)
        score = _combine(config.lam, cos, jax.lax.optimization_barrier(prior)[slots])
    else:
        score = cos
    return jnp.where(candidate, score, -jnp.inf)


def rollout_terms(bank: ExperienceBank, instructions, config: RetrievalConfig, sites=None):
    """Per query and rollout slot: ``ok`` [Q, R] (the rollout is a candidate rollout: ``candidate_rollouts``,
    of the query's site in ``sites`` [Q] when given) and the prior term (1 - lam) g(L_r) [Q, R] with L-bar the
    mean length of the query's candidate rollouts (None without prior), Sec. 3.4."""
    q = instructions.shape[0]
    if config.use_instruction_filter or sites is not None:
        ok = jax.vmap(lambda l, s: candidate_rollouts(bank, l, config, s))(instructions, sites)
    else:
        ok = jnp.broadcast_to(bank.rollout_valid, (q, bank.max_rollouts))
    if not config.use_efficiency_prior:
        return ok, None
    lengths = bank.rollout_length.astype(jnp.float32)
    if config.ref_length is None:
        ref = reference_length(lengths, ok, axis=-1)
    else:
        ref = jnp.full((q, 1), config.ref_length, jnp.float32)  # [Q, 1], like the per-query mean above
    # materialised once, so every fusion that reads the prior reads the same bits
    return ok, jax.lax.optimization_barrier((1.0 - config.lam) * efficiency_prior(lengths, ref, config.beta))


def query_cosines(bank: ExperienceBank, query_keys):
    """cos(q, k_i) for all queries and rows: ``[Q, C] -> [Q, N]`` float32, one matmul in the bank's dtype."""
    q = _unit(query_keys).astype(bank.keys.dtype)
    return jnp.einsum("qc,nc->qn", q, bank.keys, preferred_element_type=jnp.float32)


def dense_scores(bank: ExperienceBank, cos, ok, prior, config: RetrievalConfig):
    """s-tilde [Q, N] from cos [Q, N]: the per-rollout terms broadcast over each slot's rows (no gathers,
    so XLA fuses this into the consumer), -inf where a row is no candidate; = ``candidate_scores`` per query."""
    q, n = cos.shape
    shape = (q, bank.max_rollouts, bank.slot_len)
    cos = cos.reshape(shape)
    score = cos if prior is None else _combine(config.lam, cos, prior[:, :, None])
    row_ok = retrievable_rows(bank).reshape(shape[1:])
    return jnp.where(ok[:, :, None] & row_ok, score, -jnp.inf).reshape(q, n)


def scores_at(bank: ExperienceBank, cos, rows, ok, prior, config: RetrievalConfig):
    """s-tilde at int32 ``rows`` [Q, M] given their cosines ``cos`` [Q, M]; the same formula as ``dense_scores``."""
    slots = rows // bank.slot_len
    score = cos if prior is None else _combine(config.lam, cos, jnp.take_along_axis(prior, slots, axis=-1))
    candidate = jnp.take_along_axis(ok, slots, axis=-1) & bank.valid[rows] & (bank.successor[rows] >= 0)
    return jnp.where(candidate, score, -jnp.inf)


def _on_gpu() -> bool:
    return jax.default_backend() == "gpu"


def shortlist(bank: ExperienceBank, query_keys, instructions, config: RetrievalConfig, sites=None):
    """(scores, rows) [Q, k] of the top-k candidates (``lax.top_k`` order) for flat queries [Q, C], [Q, D_l]
    (and their deployment ``sites`` [Q], or None)."""
    k = min(config.k, bank.capacity)
    if config.impl == "vmap":
        one = lambda qk, l, s: jax.lax.top_k(candidate_scores(bank, qk, l, config, s), k)
        return jax.vmap(one)(query_keys, instructions, sites)
    ok, prior = rollout_terms(bank, instructions, config, sites)
    if config.impl in ("pallas", "pallas_interpret") and (_on_gpu() or config.impl == "pallas_interpret"):
        return fused_shortlist(bank, query_keys, ok, prior, config, k, interpret=config.impl == "pallas_interpret")
    cos = query_cosines(bank, query_keys)
    scores = dense_scores(bank, cos, ok, prior, config)
    if config.impl == "plain":
        return jax.lax.top_k(scores, k)
    n = bank.capacity
    block = config.top_k_block or topk.block_size(n, k)
    if (config.top_k_block is None and n < topk.MIN_TWO_STAGE) or -(-n // block) < k:
        return jax.lax.top_k(scores, k)
    at = lambda rows: scores_at(bank, jnp.take_along_axis(cos, rows, axis=-1), rows, ok, prior, config)
    return topk.top_k_from_maxima(topk.block_maxima(scores, block), at, n, k, block)


def fused_shortlist(bank: ExperienceBank, query_keys, ok, prior, config: RetrievalConfig, k: int, *, sub: int = 16,
                    block_n: int | None = None, persistent: int | None = None, interpret: bool = False):
    """Top-k candidates (``lax.top_k`` order) with the scores of ``scores_at``: the Pallas kernel's block maxima
    (``kernels.score_block_maxima``), the k best blocks (``topk``), and their ``sub`` rows rescored by XLA. The
    selection is exact for the kernel's scores; those differ from XLA's in the last bit of the dot product, so only
    near-ties (within float32 rounding) can be resolved otherwise than by the XLA paths. Identical keys tie in
    both. ``block_n`` pins the kernel's rows per tile (None: ``efn_jax.retrieval.tiles`` plans them for the device)."""
    from efn_jax.retrieval import kernels

    n = bank.capacity
    if -(-n // sub) < k:
        cos = query_cosines(bank, query_keys)
        return jax.lax.top_k(dense_scores(bank, cos, ok, prior, config), k)
    q = _unit(query_keys).astype(bank.keys.dtype)
    bias = jnp.where(ok, 0.0 if prior is None else prior, -jnp.inf)
    row_bias = jnp.where(retrievable_rows(bank), 0.0, -jnp.inf)
    scale = 1.0 if prior is None else config.lam
    maxima = kernels.score_block_maxima(q, bank.keys, bias, row_bias, slot_len=bank.slot_len, scale=scale,
                                        sub=sub, block_n=block_n, persistent=persistent, interpret=interpret)

    def at(rows):
        # a multiply + sum XLA fuses with the gather (the gathered rows are never written out)
        cos = jnp.sum(bank.keys[rows].astype(jnp.float32) * q[:, None, :].astype(jnp.float32), axis=-1)
        return scores_at(bank, cos, rows, ok, prior, config)

    return topk.top_k_from_maxima(maxima, at, n, k, sub)


def _choose(top_scores, top_rows, top_successors, rng, config: RetrievalConfig, deterministic: bool) -> Retrieved:
    """Softmax(s-tilde / tau) over one query's shortlist (its rows and their successors) and the chosen row
    (Sec. 3.2); the argmax when ``deterministic``."""
    finite = jnp.isfinite(top_scores)
    valid = finite[0]
    logits = jnp.where(finite, top_scores / config.temperature, -jnp.inf)
    probs = jnp.where(valid, jax.nn.softmax(jnp.where(valid, logits, 0.0)), 0.0)
    if deterministic:
        choice = jnp.int32(0)
    else:
        choice = jax.random.categorical(rng, jnp.where(valid, logits, 0.0))
    row = jnp.where(valid, top_rows[choice], 0).astype(jnp.int32)
    successor = jnp.where(valid, top_successors[choice], 0).astype(jnp.int32)
    return Retrieved(row, successor, probs[choice], top_rows, probs, top_scores, valid)


def _flat_sites(site, batch):
    """The query sites as a flat [Q] int32 array (a scalar broadcast to the query dims ``batch``), or None."""
    if site is None:
        return None
    site = jnp.asarray(site, jnp.int32)
    try:
        fits = jnp.broadcast_shapes(site.shape, batch) == batch
    except ValueError:
        fits = False
    if not fits:
        raise ValueError(f"site of shape {site.shape} does not broadcast to the query batch {batch}")
    return jnp.broadcast_to(site, batch).reshape(-1)


def retrieve(bank: ExperienceBank, query_key, instruction, rng, config: RetrievalConfig = RetrievalConfig(),
             deterministic: bool = False, site=None) -> Retrieved:
    """Instruction-filtered, efficiency-aware top-k retrieval with softmax sampling (Sec. 3.2, 3.4).

    ``query_key`` [..., C] (a mean-max key, Eq. 1-2) and ``instruction`` [..., D_l] share leading dims (one
    query per env); ``rng`` is one key, split per query. ``deterministic`` takes the best-scoring row
    (argmax; used by kNN-RAG and tests) instead of sampling from softmax(s-tilde / tau). ``config.impl``
    picks the shortlist algorithm; every choice returns the same rows (see the module docstring).
    ``site`` (int32 [...] or a scalar; None: every site) scopes each query to the rollouts collected at its
    deployment site, before the instruction filter (see the module docstring).
    """
    query_key = jnp.asarray(query_key)
    instruction = jnp.asarray(instruction)
    if query_key.shape[-1] != bank.keys.shape[-1]:
        raise ValueError(f"query key has {query_key.shape[-1]} channels, bank keys have {bank.keys.shape[-1]}")
    if instruction.shape[-1] != bank.instruction_dim:
        raise ValueError(f"instruction has {instruction.shape[-1]} dims, bank stores {bank.instruction_dim}")
    batch = query_key.shape[:-1]
    if instruction.shape[:-1] != batch:
        raise ValueError(f"query batch {batch} and instruction batch {instruction.shape[:-1]} differ")
    flat_q = query_key.reshape((-1, query_key.shape[-1]))
    flat_l = instruction.reshape((-1, instruction.shape[-1]))
    rngs = jax.random.split(rng, flat_q.shape[0])
    top_scores, top_rows = shortlist(bank, flat_q, flat_l, config, _flat_sites(site, batch))
    top_rows = top_rows.astype(jnp.int32)
    choose = functools.partial(_choose, config=config, deterministic=deterministic)
    out = jax.vmap(choose)(top_scores, top_rows, bank.successor[top_rows], rngs)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)


# ----------------------------------------------------------------------------- a row-sharded bank
_ROLLOUT_FIELDS = ("rollout_instruction", "rollout_length", "rollout_success", "rollout_task", "rollout_site",
                   "rollout_valid", "rollout_uid", "rollout_inserted")


def _shard_view(bank: ExperienceBank, rollout_ok, axis_name: str) -> ExperienceBank:
    """This device's block of rows as a bank of its own slots: the per-rollout arrays (whole on every device)
    cut to the slots the block holds, with ``rollout_ok`` (the global filter) as their valid mask."""
    slots = bank.keys.shape[0] // bank.slot_len
    start = jax.lax.axis_index(axis_name) * slots
    cut = lambda x: jax.lax.dynamic_slice_in_dim(x, start, slots)
    fields = {name: cut(getattr(bank, name)) for name in _ROLLOUT_FIELDS}
    fields["rollout_valid"] = cut(rollout_ok)
    return bank.replace(**fields)


def _shard_candidates(bank: ExperienceBank, query_key, instruction, site, config: RetrievalConfig, axis_name: str):
    """This shard's top-k for one query: (scores, global rows, their successors), each ``[min(k, local rows)]``.

    The candidate rollouts (site, then instruction filter) and the reference length L-bar are global (computed
    over the whole per-rollout arrays, as ``candidate_scores`` does); ``candidate_scores`` then scores the
    local rows only; the global L-bar, a traced value, is passed to it as an argument (the config holds static
    values only)."""
    rollout_ok = candidate_rollouts(bank, instruction, config, site)
    local_config = dataclasses.replace(config, use_instruction_filter=False)
    ref = None
    if config.use_efficiency_prior and config.ref_length is None:
        ref = reference_length(bank.rollout_length.astype(jnp.float32), rollout_ok)
    view = _shard_view(bank, rollout_ok, axis_name)
    scores = candidate_scores(view, query_key, instruction, local_config, ref_length=ref)
    top_scores, top_rows = jax.lax.top_k(scores, min(config.k, view.capacity))
    offset = jax.lax.axis_index(axis_name) * view.capacity
    return top_scores, (top_rows + offset).astype(jnp.int32), bank.successor[top_rows].astype(jnp.int32)


def retrieve_sharded(bank: ExperienceBank, query_key, instruction, rng, config: RetrievalConfig = RetrievalConfig(),
                     deterministic: bool = False, axis_name: str = "data", site=None) -> Retrieved:
    """``retrieve`` over a bank whose rows are split in equal contiguous blocks along the mesh axis ``axis_name``;
    call it inside ``jax.shard_map``. Returns what ``retrieve`` returns on the whole bank for this device's queries:
    the same rows, shortlist order (ties to the lower row), successors and draws; the scores and probabilities
    to float rounding (a shard's score matmul has other shapes, and XLA may round its last bit otherwise, as it
    does for ``retrieve`` itself between query batch sizes), so only candidates closer than that could swap.

    ``bank``: the per-row arrays (keys, tokens, actions, rollout_id, step_idx, successor, valid) hold this
    device's block of rows, which must be whole slots (``max_rollouts`` divisible by the number of devices);
    the per-rollout arrays and scalars are whole on every device (``efn_jax.learning.sharding.bank_specs``).
    Every device scores every device's queries against its own rows (all-gather of the queries), keeps its
    top-k per query, and sends each device the candidates of its queries (all-to-all); the global top-k of
    the merged candidates, in shard order, breaks ties towards the lower row as ``lax.top_k`` does. ``site``
    (this device's queries' sites, or None) as in ``retrieve``."""
    query_key, instruction = jnp.asarray(query_key), jnp.asarray(instruction)
    batch = query_key.shape[:-1]
    if instruction.shape[:-1] != batch:
        raise ValueError(f"query batch {batch} and instruction batch {instruction.shape[:-1]} differ")
    flat_q = query_key.reshape((-1, query_key.shape[-1]))
    flat_l = instruction.reshape((-1, instruction.shape[-1]))
    q, sites = flat_q.shape[0], _flat_sites(site, batch)
    gather = lambda x: None if x is None else jax.lax.all_gather(x, axis_name, tiled=True)
    local = functools.partial(_shard_candidates, config=config, axis_name=axis_name)
    scores, rows, successors = jax.vmap(local, in_axes=(None, 0, 0, 0))(bank, gather(flat_q), gather(flat_l),
                                                                        gather(sites))
    shards = scores.shape[0] // q

    def mine(x):  # [shards * q, k] by query owner -> [q, shards * k] by shard, for this device's queries
        x = jax.lax.all_to_all(x.reshape((shards, q) + x.shape[1:]), axis_name, 0, 0)
        return jnp.swapaxes(x, 0, 1).reshape((q, -1))

    scores, rows, successors = mine(scores), mine(rows), mine(successors)
    top_scores, index = jax.lax.top_k(scores, min(config.k, shards * bank.capacity))
    take = lambda x: jnp.take_along_axis(x, index, axis=1)
    one = functools.partial(_choose, config=config, deterministic=deterministic)
    out = jax.vmap(one)(top_scores, take(rows), take(successors), jax.random.split(rng, q))
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)


def distance_percentile(bank: ExperienceBank, percentile: float = 95.0, max_rows: int = 4096, seed: int = 0):
    """The bank's ``percentile``-th retrieval distance (host float, the copy path's d95): over up to ``max_rows``
    retrievable rows drawn at random, the distance 1 - cos from each row's key to the nearest retrievable row of
    another rollout of the same task, the neighbour a query of that task would find. None where no row has such a
    neighbour (fewer than two rollouts of every task)."""
    import numpy as np

    rows = np.flatnonzero(np.asarray(retrievable_rows(bank)))
    slot = rows // bank.slot_len
    task = np.asarray(bank.rollout_task)[slot]
    keys = np.asarray(bank.keys, np.float32)[rows]
    queries = np.random.default_rng(seed).permutation(len(rows))[:max_rows]
    nearest = []
    for t in np.unique(task[queries]):
        mine, q = np.flatnonzero(task == t), queries[task[queries] == t]
        for block in np.array_split(q, max(1, len(q) // 256)):
            cos = keys[block] @ keys[mine].T
            cos[slot[block][:, None] == slot[mine][None, :]] = -np.inf  # another rollout's rows only
            best = cos.max(axis=1)
            nearest.extend((1.0 - best[np.isfinite(best)]).tolist())
    if not nearest:
        return None
    return float(max(np.percentile(np.asarray(nearest), percentile), 1e-6))
