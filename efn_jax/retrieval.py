"""Retrieval (Sec. 3.2, 3.4): instruction filter, efficiency prior, top-k, softmax sampling."""
from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

if TYPE_CHECKING:  # the bank module imports config, which imports this module
    from efn_jax.bank import ExperienceBank


@dataclasses.dataclass(frozen=True)
class RetrievalConfig:
    k: int = 8  # shortlist size N_k
    temperature: float = 0.05  # softmax temperature tau (the paper uses 0.05 throughout)
    top_n_rollouts: int = 32  # instruction filter: keep the n rollouts whose embeddings are closest
    lam: float = 0.9  # score = lam * cos(q, k_i) + (1 - lam) * g(L_rho(i))
    beta: float = 1.0  # g(L) = exp(-beta * L / ref_length)
    ref_length: float | None = None  # L-bar; None: the mean length of the candidate rollouts
    use_instruction_filter: bool = True
    use_efficiency_prior: bool = True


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


def instruction_filter(bank: ExperienceBank, instruction, top_n: int):
    """R_n (Sec. 3.4): a [R] mask of the ``top_n`` stored rollouts with the highest cos(l*, l_tau).

    Rollouts of one task share one embedding and so tie exactly; ties go to successful, then shorter rollouts
    (the efficiency the paper prefers) instead of to the lowest slots, so rollouts grown at deployment
    compete with the offline ones."""
    cos = _unit(bank.rollout_instruction) @ _unit(instruction)
    shortness = 1.0 - bank.rollout_length.astype(jnp.float32) / bank.slot_len
    cos = cos + TIE_BREAK * (0.5 * bank.rollout_success.astype(jnp.float32) + 0.5 * shortness)
    cos = jnp.where(bank.rollout_valid, cos, -jnp.inf)
    n = min(top_n, bank.max_rollouts)
    best, slots = jax.lax.top_k(cos, n)
    return jnp.zeros(bank.max_rollouts, bool).at[slots].set(jnp.isfinite(best))


def efficiency_prior(lengths, ref_length, beta: float):
    """g(L) = exp(-beta L / L-bar) in (0, 1], decreasing in the rollout length (Sec. 3.4)."""
    return jnp.exp(-beta * lengths.astype(jnp.float32) / ref_length)


def candidate_scores(bank: ExperienceBank, query_key, instruction, config: RetrievalConfig):
    """s-tilde_i = lam cos(q, k_i) + (1 - lam) g(L_rho(i)) over all rows, -inf where row i is no candidate
    (empty, no successor, or outside the instruction filter). ``[C], [D_l] -> [N]``."""
    slots = jnp.arange(bank.capacity) // bank.slot_len
    if config.use_instruction_filter:
        rollout_ok = instruction_filter(bank, instruction, config.top_n_rollouts)
    else:
        rollout_ok = bank.rollout_valid
    candidate = bank.valid & (bank.successor >= 0) & rollout_ok[slots]
    cos = jnp.dot(bank.keys, _unit(query_key).astype(bank.keys.dtype), preferred_element_type=jnp.float32)
    if config.use_efficiency_prior:
        lengths = bank.rollout_length.astype(jnp.float32)
        if config.ref_length is None:
            count = jnp.sum(rollout_ok)
            ref = jnp.sum(jnp.where(rollout_ok, lengths, 0.0)) / jnp.maximum(count, 1)
            ref = jnp.maximum(ref, 1.0)
        else:
            ref = config.ref_length
        score = config.lam * cos + (1.0 - config.lam) * efficiency_prior(lengths, ref, config.beta)[slots]
    else:
        score = cos
    return jnp.where(candidate, score, -jnp.inf)


def _retrieve_one(bank, query_key, instruction, rng, config: RetrievalConfig, deterministic: bool):
    scores = candidate_scores(bank, query_key, instruction, config)
    k = min(config.k, bank.capacity)
    top_scores, top_rows = jax.lax.top_k(scores, k)
    finite = jnp.isfinite(top_scores)
    valid = finite[0]
    logits = jnp.where(finite, top_scores / config.temperature, -jnp.inf)
    probs = jnp.where(valid, jax.nn.softmax(jnp.where(valid, logits, 0.0)), 0.0)
    if deterministic:
        choice = jnp.int32(0)
    else:
        choice = jax.random.categorical(rng, jnp.where(valid, logits, 0.0))
    row = jnp.where(valid, top_rows[choice], 0).astype(jnp.int32)
    successor = jnp.where(valid, bank.successor[row], 0).astype(jnp.int32)
    return Retrieved(row, successor, probs[choice], top_rows.astype(jnp.int32), probs, top_scores, valid)


def retrieve(bank: ExperienceBank, query_key, instruction, rng, config: RetrievalConfig = RetrievalConfig(),
             deterministic: bool = False) -> Retrieved:
    """Instruction-filtered, efficiency-aware top-k retrieval with softmax sampling (Sec. 3.2, 3.4).

    ``query_key`` [..., C] (a mean-max key, Eq. 1-2) and ``instruction`` [..., D_l] share leading dims (one
    query per env); ``rng`` is one key, split per query. ``deterministic`` takes the best-scoring row
    (argmax; used by kNN-RAG and tests) instead of sampling from softmax(s-tilde / tau).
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
    one = functools.partial(_retrieve_one, config=config, deterministic=deterministic)
    out = jax.vmap(one, in_axes=(None, 0, 0, 0))(bank, flat_q, flat_l, rngs)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)
