"""The Pallas kernels' tile plans (efn_jax.retrieval.tiles): sized from a card's shared memory per block, they fit the H100,
H200 and A100 at the paper's shapes, the estimate never falls below what Triton asked for on a GPU, and the planned
persistent retrieval kernel gives the plain kernel's block maxima. CPU only: plans are plain Python, and the kernels
run in interpret mode."""
from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax.retrieval import kernels, tiles

CARDS = {"H100": tiles.SMEM_H100, "H200": tiles.SMEM_H200, "A100": tiles.SMEM_A100}
N, D, SLOT = 1_000_000, 256, 100  # the retrieval benchmark's bank: 1e6 bfloat16 keys of 256 channels
PAIRS, TOKENS, CHANNELS = 256, 256, 4096  # bench/similarity.py's first case


def test_device_limits_by_kind_and_compute_capability():
    assert tiles.SMEM_H100 == tiles.SMEM_H200 == 232448 and tiles.SMEM_A100 == 166912
    for kind in ("NVIDIA H100 80GB HBM3", "NVIDIA H200", "NVIDIA GH200 480GB", "NVIDIA H100 PCIe"):
        assert tiles.smem_for_kind(kind) == 232448, kind
    assert tiles.smem_for_kind("NVIDIA A100-SXM4-80GB") == tiles.smem_for_kind("NVIDIA A100 80GB PCIe") == 166912
    assert tiles.smem_for_kind("NVIDIA RTX A1000") == 101376  # an sm_86 card, not an A100
    assert tiles.smem_for_kind("NVIDIA GeForce RTX 3090", "8.6") == 101376
    assert tiles.smem_for_kind("some future card", "9.0") == 232448
    assert tiles.smem_for_kind("some future card") == tiles.SMEM_FALLBACK == 101376
    # no GPU here, and interpret mode anywhere: the H100's figure, so that CPU tests trace the H100's tiles
    assert tiles.device_smem_limit() == tiles.device_smem_limit(interpret=True) == tiles.SMEM_H100


@pytest.mark.parametrize("card", CARDS)
@pytest.mark.parametrize("queries", [1, 256])
@pytest.mark.parametrize("persistent", [False, True])
def test_retrieval_plans_fit_the_card(card, queries, persistent):
    limit = CARDS[card]
    plan = tiles.plan_score_block_maxima(queries, D, 2, limit, persistent=persistent)
    assert plan.fits and plan.smem_limit == limit
    assert plan.smem_bytes == tiles.score_smem(plan.block_m, plan.block_n, plan.block_k, plan.num_stages, 2,
                                               persistent=persistent) <= limit
    assert plan.block_n % 16 == 0 and plan.block_m >= 16
    if persistent:
        assert plan.block_k == D  # all channels held


@pytest.mark.parametrize("card", CARDS)
def test_sinkhorn_plans_fit_the_card(card):
    limit = CARDS[card]
    cos = tiles.plan_cosine_kernel(TOKENS, TOKENS, CHANNELS, limit)
    assert cos.fits and cos.smem_bytes == tiles.cosine_smem(cos.block_m, cos.block_n, cos.block_k, cos.num_stages)
    assert cos.block_n == TOKENS and TOKENS % cos.block_m == 0
    it = tiles.plan_sinkhorn_iterations(TOKENS, TOKENS, limit)
    assert it.fits and it.smem_bytes == tiles.iteration_smem(TOKENS, it.num_warps) <= limit


def test_the_persistent_kernel_that_failed_on_an_h100_is_rejected():
    """128 queries x 128 rows x 256 bfloat16 channels, 2 stages: Triton asked for 262144 bytes of 232448."""
    assert tiles.score_smem(128, 128, D, 2, 2, persistent=True) >= 262144 > tiles.SMEM_H100
    for card in ("H100", "H200"):
        plan = tiles.plan_score_block_maxima(256, D, 2, CARDS[card], persistent=True)
        assert (plan.block_m, plan.block_n, plan.num_stages) != (128, 128, 2) or plan.fits
        assert (plan.block_m, plan.block_n, plan.block_k, plan.num_stages, plan.num_warps) == (128, 64, 256, 4, 8)
    a100 = tiles.plan_score_block_maxima(256, D, 2, tiles.SMEM_A100, persistent=True)
    assert (a100.block_m, a100.block_n, a100.num_stages) == (128, 64, 2)


def test_hopper_plans_the_preferred_tiles_where_they_fit():
    """On an H100 / H200 (and so in interpret mode) every kernel but the persistent one at d=256 runs the tiles it
    had before the plans: the same programs, the same numbers."""
    h100 = tiles.SMEM_H100
    shape = lambda p: (p.block_m, p.block_n, p.block_k, p.num_stages, p.num_warps)
    assert shape(tiles.plan_score_block_maxima(256, D, 2, h100)) == (128, 128, 64, 3, 8)
    assert shape(tiles.plan_score_block_maxima(1, 4096, 2, h100)) == (16, 128, 64, 3, 4)
    assert shape(tiles.plan_score_block_maxima(3, 24, 4, h100)) == (16, 128, 32, 3, 4)
    assert shape(tiles.plan_score_block_maxima(256, D, 2, h100, block_n=256)) == (128, 256, 64, 3, 8)
    assert shape(tiles.plan_score_block_maxima(3, 24, 4, h100, persistent=True)) == (16, 128, 32, 2, 4)
    assert shape(tiles.plan_score_block_maxima(1, D, 2, h100, persistent=True)) == (16, 128, 256, 2, 4)
    assert shape(tiles.plan_cosine_kernel(TOKENS, TOKENS, CHANNELS, h100)) == (128, 256, 32, 3, 8)
    assert shape(tiles.plan_sinkhorn_iterations(256, 256, h100)) == (64, 256, 0, 1, 8)
    assert shape(tiles.plan_sinkhorn_iterations(256, 256, h100, num_warps=16)) == (64, 256, 0, 1, 16)


# Shared memory (bytes) XLA's Triton compiler logged for these kernels on an NVIDIA H200 (jax 0.11.2): kind,
# itemsize, block_m, block_n, block_k, stages, warps, bytes. The planned tiles of the paper's shapes and, above the
# 232448-byte limit, configurations that failed to launch (the first: the persistent kernel's former tiles).
MEASURED = [
    ("persistent", 2, 128, 128, 256, 2, 8, 262144), ("persistent", 2, 128, 64, 256, 4, 8, 229376),
    ("persistent", 2, 128, 64, 256, 2, 8, 163840), ("persistent", 2, 128, 128, 256, 1, 8, 131072),
    ("persistent", 2, 16, 128, 256, 2, 4, 81920), ("persistent", 2, 64, 128, 256, 3, 4, 262144),
    ("persistent", 2, 128, 256, 256, 2, 8, 360448), ("persistent", 4, 128, 64, 256, 2, 8, 262144),
    ("persistent", 2, 128, 64, 512, 2, 8, 294912), ("persistent", 2, 128, 256, 64, 3, 8, 245760),
    ("plain", 2, 128, 128, 64, 3, 8, 98304), ("plain", 2, 16, 128, 64, 3, 4, 36864),
    ("plain", 2, 128, 256, 64, 3, 8, 147456), ("plain", 2, 128, 64, 64, 3, 8, 73728),
    ("plain", 2, 128, 128, 128, 4, 8, 262144), ("plain", 2, 128, 256, 128, 3, 8, 294912),
    ("plain", 4, 128, 256, 64, 3, 8, 262144), ("plain", 4, 128, 128, 32, 3, 8, 81920),
    ("cosine", 4, 128, 256, 32, 3, 8, 131072), ("cosine", 4, 128, 256, 64, 3, 8, 262144),
    ("cosine", 4, 256, 256, 64, 3, 8, 327680), ("cosine", 4, 64, 256, 32, 2, 8, 73728),
    ("iterations", 4, 64, 256, 0, 1, 8, 4096), ("iterations", 4, 64, 256, 0, 1, 16, 8192),
]


@pytest.mark.parametrize("case", MEASURED, ids=lambda c: "_".join(map(str, c[:7])))
def test_estimate_is_never_below_what_triton_asked_for(case):
    kind, itemsize, bm, bn, bk, stages, warps, measured = case
    if kind == "iterations":
        est = tiles.iteration_smem(bn, warps)
    elif kind == "cosine":
        est = tiles.cosine_smem(bm, bn, bk, stages, itemsize)
    else:
        est = tiles.score_smem(bm, bn, bk, stages, itemsize, persistent=kind == "persistent")
    assert est >= measured
    if kind in ("persistent", "plain") and itemsize == 2 and bm >= 64 and stages > 1 and (
            kind == "plain" or bn <= 128 and bk >= 256):
        assert est == measured  # the bfloat16 score kernels on Hopper's tensor-core path, paper-sized: exact


def test_explicit_tiles_and_impossible_limits():
    with pytest.raises(ValueError, match="multiple of sub"):
        tiles.plan_score_block_maxima(256, D, 2, block_n=40, sub=16)
    with pytest.raises(ValueError, match="no tiles"):
        tiles.plan_score_block_maxima(256, D, 2, 4096, persistent=True)
    pinned = tiles.plan_score_block_maxima(256, D, 2, tiles.SMEM_H100, persistent=True, block_n=128)
    assert (pinned.block_n, pinned.num_stages) == (128, 1) and pinned.fits


def test_persistent_kernel_lowers_with_the_planned_tiles():
    """At the shape that failed, the CUDA lowering carries the plan's stages and warps (no GPU needed)."""
    from jax import export

    fn = functools.partial(kernels.score_block_maxima, slot_len=SLOT, scale=0.9, persistent=132)
    s = jax.ShapeDtypeStruct
    checks = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    text = export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=checks)(
        s((256, D), jnp.bfloat16), s((N, D), jnp.bfloat16), s((256, N // SLOT), jnp.float32),
        s((N,), jnp.float32)).mlir_module()
    assert re.findall(r"num_stages = (\d+)", text) == ["4"] and re.findall(r"num_warps = (\d+)", text) == ["8"]


@pytest.mark.parametrize("nq, smem_limit", [(5, None), (130, 20000)])
def test_planned_persistent_kernel_matches_the_plain_kernel(nq, smem_limit):
    """Interpret mode, bfloat16 keys as in the bank, 700 rows (not a multiple of the row tile), 40 channels (not a
    power of two), candidates and rollouts filtered out; the planned tiles of an H100, and those of a 20000-byte
    limit (three query tiles of 64, 16-row tiles, 3 stages; the plain kernel planned alike). Small integer values
    make every dot product exact, so the two kernels' maxima must agree bit for bit whatever their tiles."""
    rng = np.random.default_rng(3)
    n, d, slot = 700, 40, 10
    qv, keys = (jnp.asarray(rng.integers(-3, 4, size=s), jnp.bfloat16) for s in ((nq, d), (n, d)))
    bias = np.where(rng.random((nq, n // slot)) < 0.3, -np.inf, rng.random((nq, n // slot))).astype(np.float32)
    row_bias = np.where(rng.random(n) < 0.2, -np.inf, 0.0).astype(np.float32)
    run = lambda **kw: np.asarray(jax.jit(functools.partial(
        kernels.score_block_maxima, slot_len=slot, scale=0.5, sub=16, interpret=True, smem_limit=smem_limit,
        **kw))(qv, keys, bias, row_bias))
    plan = tiles.plan_score_block_maxima(nq, d, 2, smem_limit or tiles.SMEM_H100, persistent=True)
    if smem_limit:
        assert (plan.block_m, plan.block_n, plan.num_stages) == (64, 16, 3)
    plain, persistent = run(), run(persistent=3)
    assert plain.shape == persistent.shape == (nq, -(-n // 16))
    np.testing.assert_array_equal(persistent, plain)
    dots = np.asarray(qv, np.float64) @ np.asarray(keys, np.float64).T
    ref = 0.5 * dots + np.repeat(bias, slot, 1) + row_bias
    ref = np.concatenate([ref, np.full((nq, plain.shape[1] * 16 - n), -np.inf)], 1).reshape(nq, -1, 16).max(-1)
    assert np.array_equal(np.isfinite(plain), np.isfinite(ref))
    np.testing.assert_allclose(np.where(np.isfinite(ref), plain, 0), np.where(np.isfinite(ref), ref, 0), atol=1e-6)
