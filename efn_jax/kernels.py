"""Pallas (Triton backend) GPU kernels for the two bandwidth-bound hot spots of issue 7. Optional: the XLA
paths in ``retrieval`` and ``similarity`` are the defaults, and these kernels are used only on a GPU or
when asked for in interpret mode (``interpret=True``, the CPU tests).

* ``score_block_maxima``: retrieval scores s-tilde = lam cos(q, k_i) + (1 - lam) g(L) (Sec. 3.4), -inf off
  the candidates, computed tile by tile on chip and reduced to maxima over blocks of ``sub`` rows, so the
  [Q, N] score matrix never reaches memory. ``fused_shortlist`` finishes the exact two-stage top-k of
  ``efn_jax.topk`` by rescoring the rows of the winning blocks with XLA.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from efn_jax import topk


def _pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def _whole(x):
    """The whole array as one block: the kernel indexes it itself (masked loads, gathers)."""
    return pl.BlockSpec(x.shape, lambda *_: (0,) * x.ndim)


def _score_block_max_kernel(q_ref, keys_ref, bias_ref, row_ref, out_ref, *, n, d, slot_len, rollouts, scale,
                            block_q, block_n, block_d, sub):
    """One (query tile, row tile): acc = q k^T over d in chunks, s = scale acc + bias[q, slot] + row_bias[n],
    then the total-order maximum of every ``sub`` consecutive rows."""
    qi, nj = pl.program_id(0), pl.program_id(1)
    rows = nj * block_n + jnp.arange(block_n, dtype=jnp.int32)
    in_bank = rows < n
    d_pad = q_ref.shape[-1]

    def body(c, acc):
        cols = c * block_d + jnp.arange(block_d, dtype=jnp.int32)
        qt = q_ref[:, pl.ds(c * block_d, block_d)]
        mask = in_bank[:, None] & (cols[None, :] < d) if d % block_d else in_bank[:, None]
        kt = plt.load(keys_ref.at[pl.ds(nj * block_n, block_n), pl.ds(c * block_d, block_d)], mask=mask,
                      other=0)
        return acc + jnp.dot(qt, kt.T, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, d_pad // block_d, body, jnp.zeros((block_q, block_n), jnp.float32))
    slots = jnp.minimum(rows // slot_len, rollouts - 1)
    qrows = qi * block_q + jnp.arange(block_q, dtype=jnp.int32)
    bias = bias_ref[qrows[:, None] * rollouts + slots[None, :]]
    row_bias = plt.load(row_ref.at[pl.ds(nj * block_n, block_n)], mask=in_bank, other=-jnp.inf)
    score = scale * acc + bias + row_bias[None, :]
    score = jnp.where(in_bank[None, :], score, -jnp.inf)
    out_ref[...] = topk.total_order_max(score.reshape(block_q, block_n // sub, sub), axis=-1)


def score_block_maxima(q, keys, bias, row_bias, *, slot_len: int, scale: float, sub: int = 16,
                       block_n: int = 128, interpret: bool = False):
    """Block maxima [Q, ceil(N / sub)] of s[q, i] = scale * (q_q . k_i) + bias[q, i // slot_len] + row_bias[i].

    ``q`` [Q, C] (the bank's dtype), ``keys`` [N, C], ``bias`` [Q, R] float32 (-inf: rollout filtered out),
    ``row_bias`` [N] float32 (-inf: no candidate). The maxima are those of ``topk.block_maxima`` over the
    same scores up to the float32 rounding of the dot products."""
    nq, d = q.shape
    n = keys.shape[0]
    rollouts = bias.shape[1]
    block_q = min(128, max(16, _pow2(nq)))
    block_d = min(64 if keys.dtype.itemsize <= 2 else 32, max(16, _pow2(d)))
    q_pad = -(-nq // block_q) * block_q
    d_pad = -(-d // block_d) * block_d
    qp = jnp.zeros((q_pad, d_pad), keys.dtype).at[:nq, :d].set(q.astype(keys.dtype))
    bias_p = jnp.full((q_pad, rollouts), -jnp.inf, jnp.float32).at[:nq].set(bias).reshape(-1)
    tiles = -(-n // block_n)
    kernel = functools.partial(_score_block_max_kernel, n=n, d=d, slot_len=slot_len, rollouts=rollouts,
                               scale=float(scale), block_q=block_q, block_n=block_n, block_d=block_d, sub=sub)
    maxima = pl.pallas_call(
        kernel,
        grid=(q_pad // block_q, tiles),  # query tiles vary fastest: a key tile is read once from HBM
        in_specs=[pl.BlockSpec((block_q, d_pad), lambda i, j: (i, 0)), _whole(keys), _whole(bias_p),
                  _whole(row_bias)],
        out_specs=pl.BlockSpec((block_q, block_n // sub), lambda i, j: (i, j)),
        out_shape=jax.ShapeDtypeStruct((q_pad, tiles * (block_n // sub)), jnp.float32),
        compiler_params=plt.CompilerParams(num_warps=8 if block_q >= 128 else 4, num_stages=3),
        interpret=interpret,
        name="efn_score_block_max",
    )(qp, keys, bias_p, row_bias)
    return maxima[:nq, : -(-n // sub)]


def fused_shortlist(bank, query_keys, ok, prior, config, k: int, *, sub: int = 16, interpret: bool = False):
    """Exact top-k candidates (``lax.top_k`` order) with the scores of ``retrieval.dense_scores``: kernel block
    maxima, the k best blocks (``topk``), and their ``sub`` rows rescored by XLA (``retrieval.scores_at``)."""
    from efn_jax import retrieval

    n = bank.capacity
    if -(-n // sub) < k:
        cos = retrieval.query_cosines(bank, query_keys)
        return jax.lax.top_k(retrieval.dense_scores(bank, cos, ok, prior, config), k)
    q = retrieval._unit(query_keys).astype(bank.keys.dtype)
    bias = jnp.where(ok, 0.0 if prior is None else prior, -jnp.inf)
    row_bias = jnp.where(bank.valid & (bank.successor >= 0), 0.0, -jnp.inf)
    scale = 1.0 if prior is None else config.lam
    maxima = score_block_maxima(q, bank.keys, bias, row_bias, slot_len=bank.slot_len, scale=scale, sub=sub,
                                interpret=interpret)

    def at(rows):
        cos = jnp.einsum("qmc,qc->qm", bank.keys[rows], q, preferred_element_type=jnp.float32)
        return retrieval.scores_at(bank, cos, rows, ok, prior, config)

    return topk.top_k_from_maxima(maxima, at, n, k, sub)
