"""Exact top-k by block maxima: the rows, order and values of ``lax.top_k`` at a fraction of its cost.

``lax.top_k`` over a long axis sorts on the GPU (1e6 scores per query). The two-stage form
views the N scores of a row as N/B blocks of B, takes the maximum of each block, keeps the k blocks with the
largest maxima and runs ``lax.top_k`` over their k*B entries only.

Why it is exact. Order entries as ``lax.top_k`` does: by value, then by lower index. Let e be one of the
true top k and suppose its block b was not kept. Each kept block b' has max(b') >= max(b) >= e, and where
max(b') = max(b) the tie was broken towards b' < b, whose entries all have lower indices than e. So every
kept block holds an entry that precedes e, which makes k entries ahead of e: a contradiction. The kept
blocks are gathered in ascending block order, so the survivors keep their relative index order and the
final ``lax.top_k`` breaks value ties towards the lower row exactly as the plain call does. Block maxima
are taken in the total order that ``lax.top_k`` uses (-0.0 < +0.0, via the sortable-integer image of each
float), padding entries (N not a multiple of B) are -inf with indices above every real entry, and -inf
entries (no candidate) are ranked like any other value. The top-k over the block maxima is itself computed
this way when there are many blocks. Inputs must be float32 without NaN.
"""
from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp

MIN_TWO_STAGE = 4096  # rows shorter than this use lax.top_k directly (its cost is launch-bound there)


def block_size(n: int, k: int) -> int:
    """A power of two near sqrt(n / k): it balances the block maxima (n / B) against the survivors (k B)."""
    b = 2 ** round(math.log2(max(math.sqrt(n / max(k, 1)), 1.0)))
    return int(min(max(b, 8), 1024))


def _sortable(x):
    """float32 -> int32 whose signed order is lax.top_k's total order on floats (an involution)."""
    i = jax.lax.bitcast_convert_type(x, jnp.int32)
    return i ^ ((i >> 31) & 0x7FFFFFFF)


def total_order_max(x, axis: int = -1):
    """max over ``axis`` in the order lax.top_k sorts floats by (-0.0 < +0.0); float32."""
    m = jnp.max(_sortable(x), axis=axis)
    return jax.lax.bitcast_convert_type(m ^ ((m >> 31) & 0x7FFFFFFF), jnp.float32)


def block_maxima(x, block: int):
    """[Q, N] -> [Q, ceil(N / block)] block maxima, the tail block padded with -inf."""
    q, n = x.shape
    nb = -(-n // block)
    padded = jnp.pad(x, ((0, 0), (0, nb * block - n)), constant_values=-jnp.inf)
    return total_order_max(padded.reshape(q, nb, block))


def top_k_in_blocks(at: Callable, blocks, n: int, k: int, block: int):
    """Stage two: ``lax.top_k`` over the entries of the chosen ``blocks`` [Q, k] (any order).

    ``at(rows)`` returns the values at int32 ``rows`` [Q, M] (all < n). Returns (values, rows) [Q, k]."""
    q = blocks.shape[0]
    blocks = jnp.sort(blocks, axis=-1)  # ascending: survivors keep the index order that breaks ties
    rows = (blocks[:, :, None] * block + jnp.arange(block, dtype=blocks.dtype)).reshape(q, -1)
    inside = rows < n
    vals = jnp.where(inside, at(jnp.minimum(rows, n - 1)), -jnp.inf)
    top, pos = jax.lax.top_k(vals, k)
    return top, jnp.take_along_axis(rows, pos, axis=-1).astype(jnp.int32)


def top_k_from_maxima(maxima, at: Callable, n: int, k: int, block: int, min_size: int = MIN_TWO_STAGE):
    """Exact top-k of N values given their block maxima [Q, ceil(N / block)] and ``at`` (see above)."""
    _, blocks = top_k_2d(maxima, k, None, min_size)
    return top_k_in_blocks(at, blocks, n, k, block)


def top_k_2d(x, k: int, block: int | None = None, min_size: int = MIN_TWO_STAGE):
    """``lax.top_k(x, k)`` for float32 x [Q, N], by block maxima when N is large (``block`` forces it)."""
    n = x.shape[-1]
    b = block or block_size(n, k)
    if x.dtype != jnp.float32 or (block is None and n < min_size) or -(-n // b) < k:
        return jax.lax.top_k(x, k)
    at = lambda rows: jnp.take_along_axis(x, rows, axis=-1)
    return top_k_from_maxima(block_maxima(x, b), at, n, k, b, min_size)


def top_k(x, k: int, block: int | None = None, min_size: int = MIN_TWO_STAGE):
    """Drop-in exact ``lax.top_k`` over the last axis of float32 ``x`` [..., N] (no NaN): same values, same
    indices, same order. ``block`` forces a block size (tests); ``min_size`` is the plain-path threshold."""
    x = jnp.asarray(x)
    lead, n = x.shape[:-1], x.shape[-1]
    vals, idx = top_k_2d(x.reshape((-1, n)), k, block, min_size)
    return vals.reshape(lead + (k,)), idx.reshape(lead + (k,))
