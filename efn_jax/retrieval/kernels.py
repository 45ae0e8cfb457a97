"""Pallas (Triton backend) GPU kernels for the two bandwidth-bound hot spots, retrieval and Sinkhorn. Optional:
the XLA paths in ``retrieval`` and ``similarity`` are the defaults, and these kernels are used only on a GPU or
when asked for in interpret mode (``interpret=True``, the CPU tests).

* ``score_block_maxima``: retrieval scores s-tilde = lam cos(q, k_i) + (1 - lam) g(L) (Sec. 3.4), -inf off
  the candidates, computed tile by tile on chip and reduced to maxima over blocks of ``sub`` rows, so the
  [Q, N] score matrix never reaches memory. ``retrieval.fused_shortlist`` finishes the exact two-stage top-k
  of ``efn_jax.retrieval.topk`` by rescoring the rows of the winning blocks with XLA.
* ``sinkhorn_score``: sim(X, Y) of App. B.2 in two kernels. The first computes, per pair and block of rows,
  S = X Y^T / (|x_i| |y_j|) with the norms accumulated from the same tiles (every input read once) and
  writes the row-shifted kernel K = exp((S - max_j S) / eps) and the row maxima m. The second runs the
  ``n_iter`` scaling iterations of ``similarity.sinkhorn_scalings`` per pair in ONE pass over K per
  iteration: a block of rows gives its row sums, hence its u = a / (K v), and at once its share of K^T u.
  Blocks are visited in alternating order so the ones read last are re-read first (cache reuse). The score
  sum_ij u_i K_ij v_j S_ij recovers S = m + eps log K. With ``bf16=True`` the iterations run on K rounded to
  bfloat16, two values packed per 32-bit word, so that a 256 x 256 pair's K stays on chip (opt-in until timed).

Every kernel takes its tiles and pipeline stages from ``efn_jax.retrieval.tiles`` at trace time: the largest of its
configurations whose estimated shared memory fits the device's limit per block (232448 bytes on Hopper, 166912 on
sm_80), so that a launch does not fail on a card or at a shape that fixed tiles would not fit. Under Hopper's limit
(and in interpret mode, which plans for it) the persistent retrieval kernel at d=256 runs 64-row key tiles, since
128 x 128 tiles ask for 262144 bytes (``tiles.plan_score_block_maxima``).
"""
from __future__ import annotations

import functools
import operator
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from efn_jax.retrieval import tiles, topk


_pow2 = tiles.pow2


def _whole(x):
    """The whole array as one block: the kernel indexes it itself (masked loads, gathers)."""
    return pl.BlockSpec(x.shape, lambda *_: (0,) * x.ndim)


def _tile_maxima(acc, bias_ref, row_ref, qi, nj, *, n, slot_len, rollouts, scale, block_q, block_n, sub):
    """Scores of one (query tile, row tile) from its dot products ``acc`` [block_q, block_n]: scale acc +
    bias[q, slot] + row_bias[n] (-inf outside the bank), reduced to the total-order max of each ``sub`` rows."""
    rows = nj * block_n + jnp.arange(block_n, dtype=jnp.int32)
    in_bank = rows < n
    slots = jnp.minimum(jax.lax.div(rows, jnp.int32(slot_len)), rollouts - 1)
    qrows = qi * block_q + jnp.arange(block_q, dtype=jnp.int32)
    bias = bias_ref[qrows[:, None] * rollouts + slots[None, :]]
    row_bias = plt.load(row_ref.at[pl.ds(nj * block_n, block_n)], mask=in_bank, other=-jnp.inf)
    score = jnp.where(in_bank[None, :], scale * acc + bias + row_bias[None, :], -jnp.inf)
    return topk.total_order_max(score.reshape(block_q, block_n // sub, sub), axis=-1)


def _score_block_max_kernel(q_ref, keys_ref, bias_ref, row_ref, out_ref, *, d, block_d, **tile):
    """One (query tile, row tile): acc = q k^T over d in chunks of ``block_d``, then ``_tile_maxima``."""
    qi, nj = pl.program_id(0), pl.program_id(1)
    block_n = tile["block_n"]
    in_bank = nj * block_n + jnp.arange(block_n, dtype=jnp.int32) < tile["n"]

    def body(c, acc):
        cols = c * block_d + jnp.arange(block_d, dtype=jnp.int32)
        qt = q_ref[:, pl.ds(c * block_d, block_d)]
        mask = in_bank[:, None] & (cols[None, :] < d) if d % block_d else in_bank[:, None]
        kt = plt.load(keys_ref.at[pl.ds(nj * block_n, block_n), pl.ds(c * block_d, block_d)], mask=mask,
                      other=0.0)
        return acc + jnp.dot(qt, kt.T, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, q_ref.shape[-1] // block_d, body,
                            jnp.zeros((tile["block_q"], block_n), jnp.float32))
    out_ref[...] = _tile_maxima(acc, bias_ref, row_ref, qi, nj, **tile)


def _score_block_max_persistent_kernel(q_ref, keys_ref, bias_ref, row_ref, out_ref, *, d, programs, steps,
                                       **tile):
    """A query tile loaded once, then row tiles pid, pid + programs, ... (``steps`` of them) against it."""
    qi, pid = pl.program_id(0), pl.program_id(1)
    block_q, block_n, sub = tile["block_q"], tile["block_n"], tile["sub"]
    q = q_ref[...]
    col_ok = jnp.arange(q.shape[-1], dtype=jnp.int32) < d

    def body(t, carry):
        nj = pid + t * programs
        in_bank = nj * block_n + jnp.arange(block_n, dtype=jnp.int32) < tile["n"]
        kt = plt.load(keys_ref.at[pl.ds(nj * block_n, block_n), pl.ds(0, q.shape[-1])],
                      mask=in_bank[:, None] & col_ok[None, :], other=0.0)
        acc = jnp.dot(q, kt.T, preferred_element_type=jnp.float32)
        width = block_n // sub
        out_ref[pl.ds(qi * block_q, block_q), pl.ds(nj * width, width)] = _tile_maxima(
            acc, bias_ref, row_ref, qi, nj, **tile)
        return carry

    jax.lax.fori_loop(0, steps, body, jnp.int32(0))


def score_block_maxima(q, keys, bias, row_bias, *, slot_len: int, scale: float, sub: int = 16,
                       block_n: int | None = None, persistent: int | None = None, interpret: bool = False,
                       plan: tiles.TilePlan | None = None, smem_limit: int | None = None):
    """Block maxima [Q, ceil(N / sub)] of s[q, i] = scale * (q_q . k_i) + bias[q, i // slot_len] + row_bias[i].

    ``q`` [Q, C] (the bank's dtype), ``keys`` [N, C], ``bias`` [Q, R] float32 (-inf: rollout filtered out),
    ``row_bias`` [N] float32 (-inf: no candidate). The maxima are those of ``topk.block_maxima`` over the
    same scores up to the float32 rounding of the dot products. One program per (query tile, row tile), or
    with ``persistent`` = P (C <= 512) P programs per query tile that keep it on chip and loop over the row
    tiles (the query tile is then read once per program instead of once per row tile).

    The tiles come from ``plan`` when given, else from ``tiles.plan_score_block_maxima`` for this shape under
    ``smem_limit`` bytes of shared memory per block (default: the device's, ``tiles.device_smem_limit``), with
    ``block_n`` rows per tile when given: the largest that fit, so that the launch does not fail on a card with
    less shared memory than the tiles were tuned on."""
    nq, d = q.shape
    n = keys.shape[0]
    rollouts = bias.shape[1]
    d_pad = max(16, _pow2(d))  # the persistent kernel's: all channels at once
    if persistent and d_pad > 512:
        raise ValueError(f"the persistent kernel keeps a [block_q, C] tile on chip: C={d} > 512")
    if plan is None:
        limit = smem_limit or tiles.device_smem_limit(interpret=interpret)
        plan = tiles.plan_score_block_maxima(nq, d, keys.dtype.itemsize, limit, persistent=bool(persistent),
                                             block_n=block_n, sub=sub)
    block_q, block_n, block_d = plan.block_m, plan.block_n, plan.block_k
    if block_n % sub:
        raise ValueError(f"block_n={block_n} must be a multiple of sub={sub}")
    if persistent and block_d != d_pad:
        raise ValueError(f"the persistent kernel holds all {d_pad} (padded) channels: plan.block_k={block_d}")
    q_pad = -(-nq // block_q) * block_q
    d_pad = d_pad if persistent else -(-d // block_d) * block_d
    qp = jnp.zeros((q_pad, d_pad), keys.dtype).at[:nq, :d].set(q.astype(keys.dtype))
    bias_p = jnp.full((q_pad, rollouts), -jnp.inf, jnp.float32).at[:nq].set(bias).reshape(-1)
    row_tiles = -(-n // block_n)
    tile = dict(n=n, slot_len=slot_len, rollouts=rollouts, scale=float(scale), block_q=block_q, block_n=block_n,
                sub=sub)
    common = dict(in_specs=[pl.BlockSpec((block_q, d_pad), lambda i, j: (i, 0)), _whole(keys), _whole(bias_p),
                            _whole(row_bias)],
                  compiler_params=plt.CompilerParams(num_warps=plan.num_warps, num_stages=plan.num_stages),
                  interpret=interpret, name="efn_score_block_max")
    if persistent:
        steps = -(-row_tiles // persistent)
        shape = jax.ShapeDtypeStruct((q_pad, persistent * steps * (block_n // sub)), jnp.float32)
        kernel = functools.partial(_score_block_max_persistent_kernel, d=d, programs=persistent, steps=steps,
                                   **tile)
        maxima = pl.pallas_call(kernel, grid=(q_pad // block_q, persistent), out_shape=shape,
                                out_specs=_whole(shape), **common)(qp, keys, bias_p, row_bias)
    else:
        kernel = functools.partial(_score_block_max_kernel, d=d, block_d=block_d, **tile)
        maxima = pl.pallas_call(
            kernel,
            grid=(q_pad // block_q, row_tiles),  # query tiles vary fastest: a key tile is read once from HBM
            out_specs=pl.BlockSpec((block_q, block_n // sub), lambda i, j: (i, j)),
            out_shape=jax.ShapeDtypeStruct((q_pad, row_tiles * (block_n // sub)), jnp.float32), **common,
        )(qp, keys, bias_p, row_bias)
    return maxima[:nq, : -(-n // sub)]


def _cosine_kernel_kernel(x_ref, y_ref, k_ref, m_ref, *, l1, l2, c, eps, block_m, block_c, l2p):
    """Rows [i*block_m, +block_m) of pair p: S over C in chunks (norms from the same tiles), then K and m."""
    i, p = pl.program_id(0), pl.program_id(1)
    rows = i * block_m + jnp.arange(block_m, dtype=jnp.int32)
    cols = jnp.arange(l2p, dtype=jnp.int32)

    def body(t, carry):
        acc, sx, sy = carry
        ch = t * block_c + jnp.arange(block_c, dtype=jnp.int32)
        xt = plt.load(x_ref.at[p, pl.ds(i * block_m, block_m), pl.ds(t * block_c, block_c)],
                      mask=(rows < l1)[:, None] & (ch < c)[None, :], other=0.0).astype(jnp.float32)
        yt = plt.load(y_ref.at[p, pl.ds(0, l2p), pl.ds(t * block_c, block_c)],
                      mask=(cols < l2)[:, None] & (ch < c)[None, :], other=0.0).astype(jnp.float32)
        acc = acc + jnp.dot(xt, yt.T, preferred_element_type=jnp.float32)
        return acc, sx + jnp.sum(xt * xt, axis=1), sy + jnp.sum(yt * yt, axis=1)

    init = (jnp.zeros((block_m, l2p), jnp.float32), jnp.zeros(block_m, jnp.float32), jnp.zeros(l2p, jnp.float32))
    acc, sx, sy = jax.lax.fori_loop(0, -(-c // block_c), body, init)
    s = acc / ((jnp.sqrt(sx) + 1e-6)[:, None] * (jnp.sqrt(sy) + 1e-6)[None, :])
    valid = (rows < l1)[:, None] & (cols < l2)[None, :]
    s = jnp.where(valid, s, -jnp.inf)
    m = jnp.where(rows < l1, jnp.max(s, axis=1), 0.0)
    k_ref[...] = jnp.where(valid, jnp.exp((s - m[:, None]) / eps), 0.0)
    m_ref[...] = m


def shifted_cosine_kernel(x, y, eps: float, *, interpret: bool = False, plan: tiles.TilePlan | None = None,
                          smem_limit: int | None = None):
    """K [P, L1p, L2p] = exp((S - m) / eps) (0 on the padding to powers of two) and m [P, L1p] for flat pairs
    x [P, L1, C], y [P, L2, C], S the token cosine matrix (keys.token_cosine_matrix). The tiles come from ``plan``,
    else ``tiles.plan_cosine_kernel`` under ``smem_limit`` (default: the device's): at 256 x 256 tokens, blocks of
    128 x 256 (y re-read twice per pair), where they fit."""
    pairs, l1, c = x.shape
    l2 = y.shape[1]
    l1p, l2p = max(16, _pow2(l1)), max(16, _pow2(l2))
    if plan is None:
        limit = smem_limit or tiles.device_smem_limit(interpret=interpret)
        plan = tiles.plan_cosine_kernel(l1, l2, c, limit, itemsize=max(4, x.dtype.itemsize))
    block_m, block_c = plan.block_m, plan.block_k
    kernel = functools.partial(_cosine_kernel_kernel, l1=l1, l2=l2, c=c, eps=float(eps), block_m=block_m,
                               block_c=block_c, l2p=l2p)
    return pl.pallas_call(
        kernel,
        grid=(l1p // block_m, pairs),  # row blocks of one pair vary fastest: its y tiles stay in cache
        in_specs=[_whole(x), _whole(y)],
        out_specs=[pl.BlockSpec((None, block_m, l2p), lambda i, p: (p, i, 0)),
                   pl.BlockSpec((None, block_m), lambda i, p: (p, i))],
        out_shape=[jax.ShapeDtypeStruct((pairs, l1p, l2p), jnp.float32),
                   jax.ShapeDtypeStruct((pairs, l1p), jnp.float32)],
        compiler_params=plt.CompilerParams(num_warps=plan.num_warps, num_stages=plan.num_stages),
        interpret=interpret,
        name="efn_sinkhorn_kernel",
    )(x, y)


def _bf16_bits(k):
    """float32 >= 0 -> the bits of its nearest bfloat16 (ties to even) in the high half of a uint32."""
    b = jax.lax.bitcast_convert_type(k, jnp.uint32)
    return (b + 0x7FFF + ((b >> 16) & 1)) & jnp.uint32(0xFFFF0000)


def _pack_bf16(lo, hi):
    """Two float32 blocks -> one uint32 block holding both as bfloat16 (``hi`` in the high halves)."""
    return _bf16_bits(hi) | (_bf16_bits(lo) >> 16)


def _unpack_bf16(packed):
    """``_pack_bf16``'s inverse, exact for bfloat16 values: (lo, hi) float32."""
    as_f32 = lambda bits: jax.lax.bitcast_convert_type(bits, jnp.float32)
    return as_f32(packed << 16), as_f32(packed & jnp.uint32(0xFFFF0000))


class _Blocks(NamedTuple):
    """How the Sinkhorn kernel reads K's row blocks: ``exact(r)`` the float32 pieces of row block ``r`` from memory,
    ``load(r)`` the pieces the iterations use, ``kept`` the resident blocks (packed with bfloat16), ``unkeep`` their
    unpacking, ``rows_of(r)`` the block's row slice, ``col_ok`` the valid columns of each piece."""

    exact: Callable
    load: Callable
    kept: list
    unkeep: Callable
    rows_of: Callable
    col_ok: tuple
    pieces: int
    width: int


def _blocks(k_ref, *, l2, block_r, resident, l2p, bf16) -> _Blocks:
    pieces = 2 if bf16 else 1
    w = l2p // pieces
    # the first piece is indexed without an offset, and the float32 block read whole, so that the float32 program
    # stays the one timed before the bfloat16 variant existed (bench/probes/kernel_jaxprs.py)
    iota = jnp.arange(w, dtype=jnp.int32)
    col_ok = (iota < l2,) + tuple(i * w + iota < l2 for i in range(1, pieces))
    rows_of = lambda r: pl.ds(r * block_r, block_r)

    def exact(r):
        if not bf16:
            return (k_ref[rows_of(r), :],)
        return tuple(k_ref[rows_of(r), pl.ds(i * w, w)] for i in range(pieces))

    keep = (lambda ks: _pack_bf16(*ks)) if bf16 else (lambda ks: ks)
    unkeep = _unpack_bf16 if bf16 else (lambda ks: ks)
    return _Blocks(exact, lambda r: unkeep(keep(exact(r))), [keep(exact(r)) for r in range(resident)], unkeep,
                   rows_of, col_ok, pieces, w)


def _sinkhorn_iter_kernel(k_ref, m_ref, u_ref, v_ref, score_ref, *, l1, l2, eps, n_iter, block_r, resident, l1p,
                          l2p, bf16):
    """``n_iter`` iterations u = a / (K v), v = b / (K^T u) for one pair, one pass over K each, then
    sum_ij u_i K_ij v_j S_ij with S = m + eps log K. The first ``resident`` row blocks are loaded once and
    stay on chip; the others are re-read every iteration, in alternating order.

    A block is handled as a tuple of column pieces: the float32 block itself, or with ``bf16`` its two column
    halves rounded to bfloat16 and kept packed in one uint32 [block_r, L2p / 2] (half the registers, so all
    four blocks of a 256 x 256 pair stay on chip). The score then weighs the bfloat16 K the iterations
    balanced, and takes S from the float32 K."""
    b = _blocks(k_ref, l2=l2, block_r=block_r, resident=resident, l2p=l2p, bf16=bf16)
    pieces, w = b.pieces, b.width
    nb = l1p // block_r
    streamed = nb - resident

    def row_scaling(r, ks, v):
        rows = r * block_r + jnp.arange(block_r, dtype=jnp.int32)
        rs = functools.reduce(operator.add, [jnp.sum(k * vi[None, :], axis=1) for k, vi in zip(ks, v)])
        return jnp.where(rows < l1, (1.0 / l1) / jnp.where(rows < l1, rs, 1.0), 0.0)

    def add_col_share(r, ks, v, col):
        u = row_scaling(r, ks, v)[:, None]
        return tuple(c + jnp.sum(k * u, axis=0) for c, k in zip(col, ks))

    def iteration(t, carry):
        v = carry[pieces:]
        col = tuple(jnp.zeros(w, jnp.float32) for _ in range(pieces))
        for r in range(resident):
            col = add_col_share(r, b.unkeep(b.kept[r]), v, col)

        def streamed_block(j, col):
            r = resident + jnp.where(jax.lax.rem(t, 2) == 0, j, streamed - 1 - j)  # last read, first re-read
            return add_col_share(r, b.load(r), v, col)

        col = jax.lax.fori_loop(0, streamed, streamed_block, col)
        return v + tuple(jnp.where(ok, (1.0 / l2) / jnp.where(ok, c, 1.0), 0.0) for c, ok in zip(col, b.col_ok))

    v0 = tuple(ok.astype(jnp.float32) for ok in b.col_ok)
    carry = jax.lax.fori_loop(0, n_iter, iteration, v0 + v0)
    v_prev, v = carry[:pieces], carry[pieces:]

    def score(r, ks, acc):
        u = row_scaling(r, ks, v_prev)  # the u of the last iteration, recomputed bit for bit
        u_ref[b.rows_of(r)] = u
        m = m_ref[b.rows_of(r)][:, None]
        for k, k32, vi in zip(ks, b.exact(r) if bf16 else ks, v):
            s = m + eps * jnp.log(jnp.where(k32 > 0, k32, 1.0))
            acc = acc + jnp.sum(jnp.where(k32 > 0, u[:, None] * k * vi[None, :] * s, 0.0))
        return acc

    total = jnp.float32(0.0)
    for r in range(resident):
        total = score(r, b.unkeep(b.kept[r]), total)
    total = jax.lax.fori_loop(resident, nb, lambda r, acc: score(r, b.load(r), acc), total)
    _write_v(v_ref, v, w, bf16)
    score_ref[...] = jnp.full((1,), total, jnp.float32)


def _write_v(v_ref, v, w, bf16):
    if bf16:
        for i, vi in enumerate(v):
            v_ref[pl.ds(i * w, w)] = vi
    else:
        v_ref[...] = v[0]


def sinkhorn_iterations(kernel, m, l1: int, l2: int, eps: float, n_iter: int, *, interpret: bool = False,
                        num_warps: int | None = None, resident: int | None = None, bf16: bool = False,
                        plan: tiles.TilePlan | None = None, smem_limit: int | None = None):
    """(u [P, L1p], v [P, L2p], sum(P * S) [P]) from ``shifted_cosine_kernel``'s K and m. A pair's K is cut in
    row blocks of 16384 values; ``resident`` of them (default: all when there is one, else none) are kept
    on chip across the iterations, ``num_warps`` (default 4 or 8 by block size) per pair. ``bf16`` iterates
    on K rounded to bfloat16 (``_sinkhorn_iter_kernel``; there ``resident`` defaults to all blocks). The row
    blocks and warps come from ``plan``, else ``tiles.plan_sinkhorn_iterations`` under ``smem_limit`` (default:
    the device's)."""
    pairs, l1p, l2p = kernel.shape
    if plan is None:
        limit = smem_limit or tiles.device_smem_limit(interpret=interpret)
        plan = tiles.plan_sinkhorn_iterations(l1p, l2p, limit, num_warps=num_warps)
    block_r, warps = plan.block_m, plan.num_warps
    nb = l1p // block_r
    default = nb if bf16 or nb == 1 else 0
    resident = min(nb, default if resident is None else resident)
    body = functools.partial(_sinkhorn_iter_kernel, bf16=bf16, l1=l1, l2=l2,
                             eps=float(eps), n_iter=int(n_iter), block_r=block_r, resident=resident, l1p=l1p, l2p=l2p)
    return pl.pallas_call(
        body,
        grid=(pairs,),
        in_specs=[pl.BlockSpec((None, l1p, l2p), lambda p: (p, 0, 0)), pl.BlockSpec((None, l1p), lambda p: (p, 0))],
        out_specs=[pl.BlockSpec((None, l1p), lambda p: (p, 0)), pl.BlockSpec((None, l2p), lambda p: (p, 0)),
                   pl.BlockSpec((None, 1), lambda p: (p, 0))],
        out_shape=[jax.ShapeDtypeStruct((pairs, l1p), jnp.float32), jax.ShapeDtypeStruct((pairs, l2p), jnp.float32),
                   jax.ShapeDtypeStruct((pairs, 1), jnp.float32)],
        compiler_params=plt.CompilerParams(num_warps=warps, num_stages=plan.num_stages),
        interpret=interpret,
        name="efn_sinkhorn_iterations",
    )(kernel, m)


def _flat_pairs(x, y):
    x, y = jnp.asarray(x), jnp.asarray(y)
    lead = jnp.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    x = jnp.broadcast_to(x, lead + x.shape[-2:]).reshape((-1,) + x.shape[-2:])
    y = jnp.broadcast_to(y, lead + y.shape[-2:]).reshape((-1,) + y.shape[-2:])
    return x, y, lead


def sinkhorn_score(x, y, eps: float, n_iter: int, *, interpret: bool = False, pair_chunk: int | None = None,
                   num_warps: int | None = None, resident: int | None = None, bf16: bool = False):
    """sum_ij P_ij S_ij [...] for x [..., L1, C], y [..., L2, C] (broadcast leading dims), App. B.2.

    ``pair_chunk`` runs the iteration kernel on that many pairs at a time, one launch after the other, so
    that the K read by one launch (pairs * L1 * L2 * 4 bytes) can stay in the L2 cache; it, ``num_warps``,
    ``resident`` and ``bf16`` (see ``sinkhorn_iterations``) are tuning knobs."""
    xf, yf, lead = _flat_pairs(x, y)
    k, m = shifted_cosine_kernel(xf, yf, eps, interpret=interpret)
    it = functools.partial(sinkhorn_iterations, l1=xf.shape[1], l2=yf.shape[1], eps=eps, n_iter=n_iter,
                           interpret=interpret, num_warps=num_warps, resident=resident, bf16=bf16)
    pairs = k.shape[0]
    chunk = pair_chunk or pairs
    score = jnp.concatenate([it(k[c:c + chunk], m[c:c + chunk])[2] for c in range(0, pairs, chunk)])
    return score[:, 0].reshape(lead)


def sinkhorn_plan_and_cosine(x, y, eps: float, n_iter: int, *, interpret: bool = False):
    """(P [..., L1, L2], S [..., L1, L2]) by the kernels (P = diag(u) K diag(v))."""
    from efn_jax.memory.keys import token_cosine_matrix

    xf, yf, lead = _flat_pairs(x, y)
    l1, l2 = xf.shape[1], yf.shape[1]
    k, m = shifted_cosine_kernel(xf, yf, eps, interpret=interpret)
    u, v, _ = sinkhorn_iterations(k, m, l1, l2, eps, n_iter, interpret=interpret)
    plan = (u[:, :, None] * k * v[:, None, :])[:, :l1, :l2]
    return plan.reshape(lead + (l1, l2)), token_cosine_matrix(x, y)
