"""Tile plans for the Pallas (Triton) kernels of ``efn_jax.retrieval.kernels``, sized from the device's shared memory.

Triton keeps a kernel's pipelined dot operands and the scratch of its layout changes in shared memory, and a launch
that asks for more than the device's per-block maximum fails at run time ("RESOURCE_EXHAUSTED: Shared memory size
limit exceeded"). Hard-coded tiles that fit one card can thus fail on another, or at another shape: the persistent
retrieval kernel's 128 x 128 tiles ask for 262144 bytes of the 232448 a Hopper card (sm_90) allows at d=256,
bfloat16. Each kernel therefore takes its tiles from a ``TilePlan``: the first configuration, in the kernel's order
of preference (its fastest tiles on Hopper first, then ever smaller ones), whose estimated shared memory fits the
limit. Everything here
except ``device_smem_limit`` is plain Python, so a plan can be checked for any card on a machine without one.

The estimate (bytes), as Triton lays these kernels out:

    operands = num_stages * (block_m + block_n) * block_k * itemsize     pipelined tiles of both dot operands
    held     = block_m * C * itemsize                                    the persistent kernel's query tile
    scratch  = block_m * block_n * 4                                     the float32 dot result changing layout

* ``score_block_maxima`` (one program per tile): max(operands, scratch). The scratch (before the block maxima and
  the store) is used after the loop over channel chunks, when the operand buffers are free, and Triton's
  allocator gives both the same memory.
* persistent ``score_block_maxima``: held + num_stages * block_n * C * itemsize + scratch. The query tile stays
  on chip, and every step of the loop over row tiles reduces its scores, so all three are live at once. The
  failing configuration (block_m=128, C=256, block_n=128, bfloat16, 2 stages) gives 65536 + 131072 + 65536 =
  262144 bytes, the figure Triton requested.
* ``shifted_cosine_kernel``: max(operands, scratch) with float32 operands (block_m rows of x, all L2p rows of y,
  block_k channels), as the plain retrieval kernel.
* ``sinkhorn_iterations``: no dot; its row blocks live in registers (16384 values), and shared memory holds only
  the scratch of the cross-warp column sums, num_warps * block_n * 4 bytes.

The estimate is meant to bound what XLA's Triton compiler logs as each kernel's shared memory ("Shared memory
usage", with ``TF_CPP_VMODULE=xtile_compiler=2``): exact where the dots pipeline every stage, above it where they
pipeline one stage fewer (16-query tiles, 4-byte operands, and Triton's pipeline for pre-Hopper tensor cores). The
comparison with the logged sizes is in bench/results/README.md ("Tiles sized from the device's shared memory");
``tests/test_tiles.py`` keeps a sample of the logged figures.
"""
from __future__ import annotations

import dataclasses
import re

# the opt-in maximum of shared memory per block (cudaDevAttrMaxSharedMemoryPerBlockOptin), bytes
SMEM_HOPPER = 232448  # sm_90: H100, H200, GH200 (227 KiB)
SMEM_H100 = SMEM_HOPPER
SMEM_H200 = SMEM_HOPPER
SMEM_A100 = 166912  # sm_80 (163 KiB)
SMEM_FALLBACK = 101376  # sm_86 (99 KiB): the least of the recent cards, for a GPU this table does not know
DEFAULT_SMEM = SMEM_H100  # no GPU (CPU, interpret mode): the H100's plan, so that the CPU tests run the GPU's tiles

# model names in device_kind ("NVIDIA H100 80GB HBM3", "NVIDIA GH200 480GB", "NVIDIA A100-SXM4-80GB"), matched as
# whole words: "RTX A1000" is no A100
_KIND_SMEM = (("GH200", SMEM_HOPPER), ("H200", SMEM_HOPPER), ("H100", SMEM_HOPPER), ("H800", SMEM_HOPPER),
              ("A100", SMEM_A100), ("A800", SMEM_A100))
# compute capability -> limit, for a kind the table above does not name (CUDA programming guide, table 21)
_CC_SMEM = {"8.0": SMEM_A100, "8.7": SMEM_A100, "9.0": SMEM_HOPPER, "10.0": SMEM_HOPPER, "10.3": SMEM_HOPPER,
            "8.6": SMEM_FALLBACK, "8.9": SMEM_FALLBACK, "12.0": SMEM_FALLBACK}

ACC_BYTES = 4  # the float32 accumulator
ROW_BLOCK_VALUES = 16384  # a Sinkhorn row block of float32 values held in registers


def smem_for_kind(kind: str, compute_capability: str | None = None) -> int:
    """The per-block shared-memory limit of a GPU named ``kind`` (``jax.Device.device_kind``), else of its compute
    capability, else ``SMEM_FALLBACK`` (a plan that fits the smallest recent card is slow elsewhere, not wrong)."""
    for key, limit in _KIND_SMEM:
        if re.search(rf"\b{key}\b", kind, re.IGNORECASE):
            return limit
    return _CC_SMEM.get(str(compute_capability), SMEM_FALLBACK)


def device_smem_limit(device=None, *, interpret: bool = False) -> int:
    """Shared memory per block (bytes) a kernel may use on ``device`` (default: the first), read at trace time.

    A GPU's figure comes from its kind or compute capability (``smem_for_kind``): jax exposes no shared-memory
    attribute. Off a GPU, and in interpret mode (where nothing runs on chip), it is
    ``DEFAULT_SMEM``, the H100's: interpret-mode tests then trace the tiles an H100 or H200 runs."""
    if interpret:
        return DEFAULT_SMEM
    import jax

    device = device or jax.devices()[0]
    if device.platform != "gpu":
        return DEFAULT_SMEM
    return smem_for_kind(getattr(device, "device_kind", ""), getattr(device, "compute_capability", None))


@dataclasses.dataclass(frozen=True)
class TilePlan:
    """One kernel's tiles, in the terms of a dot [block_m, block_k] x [block_k, block_n]:

    * ``score_block_maxima``: block_m queries x block_n bank rows, channels in chunks of block_k (the persistent
      kernel: block_k = C, the padded channel count, all held at once);
    * ``shifted_cosine_kernel``: block_m rows of x x all block_n = L2p rows of y, channels in chunks of block_k;
    * ``sinkhorn_iterations``: row blocks of block_m rows x block_n = L2p columns (block_k = 0: no dot).

    ``smem_bytes`` is the estimate (module docstring) and ``smem_limit`` the limit it was planned for."""

    kernel: str
    block_m: int
    block_n: int
    block_k: int
    num_stages: int
    num_warps: int
    smem_bytes: int
    smem_limit: int

    @property
    def fits(self) -> bool:
        return self.smem_bytes <= self.smem_limit

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __str__(self) -> str:
        return (f"{self.kernel}: block_m={self.block_m} block_n={self.block_n} block_k={self.block_k} "
                f"stages={self.num_stages} warps={self.num_warps} smem~{self.smem_bytes}/{self.smem_limit} B")


# ----------------------------------------------------------------------------------------------- estimates
def score_smem(block_m: int, block_n: int, block_k: int, num_stages: int, itemsize: int, *,
               persistent: bool = False) -> int:
    """Estimated shared memory (bytes) of ``score_block_maxima`` (module docstring); ``block_k`` is the channel
    chunk, or for the persistent kernel the padded channel count C."""
    scratch = block_m * block_n * ACC_BYTES
    if persistent:
        return block_m * block_k * itemsize + num_stages * block_n * block_k * itemsize + scratch
    return max(num_stages * (block_m + block_n) * block_k * itemsize, scratch)


def cosine_smem(block_m: int, l2p: int, block_k: int, num_stages: int, itemsize: int = 4) -> int:
    """Estimated shared memory (bytes) of ``shifted_cosine_kernel``: as the plain ``score_smem``."""
    return score_smem(block_m, l2p, block_k, num_stages, itemsize)


def iteration_smem(l2p: int, num_warps: int) -> int:
    """Estimated shared memory (bytes) of ``sinkhorn_iterations``: the cross-warp scratch of a column sum."""
    return num_warps * l2p * ACC_BYTES


# ----------------------------------------------------------------------------------------------- plans
def pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def _halvings(start: int, floor: int):
    """start, start / 2, ... down to ``floor`` (at least once)."""
    out = [start]
    while out[-1] // 2 >= floor:
        out.append(out[-1] // 2)
    return out


def _first_fit(kernel: str, candidates, estimate, limit: int, what: str) -> TilePlan:
    """The first candidate (block_m, block_n, block_k, num_stages, num_warps) whose ``estimate`` (of the same
    five) fits ``limit``; none fitting is an error at trace time rather than a failed launch."""
    smallest = None
    for bm, bn, bk, stages, warps in candidates:
        need = estimate(bm, bn, bk, stages, warps)
        plan = TilePlan(kernel, bm, bn, bk, stages, warps, need, limit)
        if need <= limit:
            return plan
        smallest = plan if smallest is None or need < smallest.smem_bytes else smallest
    raise ValueError(f"no tiles of {kernel} fit {limit} bytes of shared memory per block for {what}; "
                     f"the smallest tried: {smallest}")


def _warps(block_m: int) -> int:
    return 8 if block_m >= 128 else 4


IN_FLIGHT_ROWS = 256  # the persistent kernel's key rows in flight (rows per tile x stages)
MAX_STAGES = 4


def plan_score_block_maxima(nq: int, d: int, itemsize: int, smem_limit: int = DEFAULT_SMEM, *,
                            persistent: bool = False, block_n: int | None = None, sub: int = 16) -> TilePlan:
    """Tiles of ``kernels.score_block_maxima`` for ``nq`` queries of ``d`` channels stored with ``itemsize``
    bytes, under ``smem_limit`` bytes per block. ``block_n`` pins the rows per tile (else 128, 64, ... down to
    ``sub``, which must divide it).

    One program per tile: block_q = min(128, pow2(nq)) queries (16 at least), 3 stages of 64-channel chunks (32
    for 4-byte keys), the preferred tiles; where they do not fit, 2 stages, then smaller chunks, rows and
    queries, in that order.

    Persistent: the whole padded channel count (pow2(d), <= 512 by the kernel) held on chip with block_q
    queries, and of the row tiles and stages that fit, the most key rows in flight (block_n x stages, at most
    ``IN_FLIGHT_ROWS``, stages at most ``MAX_STAGES``), the larger tile on a tie; fewer queries per tile only
    where nothing fits (each extra query tile reads every key once more). At d=256 bfloat16 under Hopper's limit
    that is 64 rows x 4 stages (128 x 2 asks for 262144 bytes); more key rows in flight hide more of the HBM
    latency, the kernel's bound."""
    block_q = min(128, max(16, pow2(nq)))
    rows = [block_n] if block_n else [b for b in (128, 64, 32, 16) if b >= sub]
    if any(b % sub for b in rows):
        raise ValueError(f"block_n={block_n} must be a multiple of sub={sub}")
    what = f"Q={nq} C={d} itemsize={itemsize}" + (" persistent" if persistent else "")
    if persistent:
        d_pad = max(16, pow2(d))
        depth = [(bn, st) for bn in rows for st in range(MAX_STAGES, 0, -1)
                 if bn * st <= max(IN_FLIGHT_ROWS, bn)]
        depth.sort(key=lambda c: (c[0] * c[1], c[0]), reverse=True)
        cands = [(bq, bn, d_pad, st, _warps(bq)) for bq in _halvings(block_q, 16) for bn, st in depth]
        est = lambda bm, bn, bk, st, _: score_smem(bm, bn, bk, st, itemsize, persistent=True)
        return _first_fit("score_block_maxima/persistent", cands, est, smem_limit, what)
    block_d = min(64 if itemsize <= 2 else 32, max(16, pow2(d)))
    chunks = _halvings(block_d, 16)
    cands = [(bq, bn, bd, stages, _warps(bq))
             for bq in _halvings(block_q, 16) for bn in rows
             for bd, stages in [(bd, s) for bd in chunks for s in (3, 2)] + [(chunks[-1], 1)]]
    est = lambda bm, bn, bk, st, _: score_smem(bm, bn, bk, st, itemsize)
    return _first_fit("score_block_maxima", cands, est, smem_limit, what)


def plan_cosine_kernel(l1: int, l2: int, c: int, smem_limit: int = DEFAULT_SMEM, itemsize: int = 4) -> TilePlan:
    """Tiles of ``kernels.shifted_cosine_kernel`` for pairs of L1 x L2 tokens with ``c`` channels: block_m rows of x
    such that a [block_m, L2p] float32 block holds 32768 values (at most L1p, at least 16), channel chunks of 32
    (16 when C <= 16), 3 stages, the preferred tiles; where they do not fit, 2 stages, smaller chunks, fewer
    rows."""
    l1p, l2p = max(16, pow2(l1)), max(16, pow2(l2))
    block_m = min(l1p, max(16, min(l1p, 32768 // l2p)))
    block_c = min(32, max(16, pow2(c)))
    cands = [(bm, l2p, bc, stages, 8 if bm * l2p >= 8192 else 4)
             for bm in _halvings(block_m, 16)
             for bc, stages in [(bc, s) for bc in _halvings(block_c, 16) for s in (3, 2)] + [(16, 1)]]
    est = lambda bm, bn, bk, st, _: cosine_smem(bm, bn, bk, st, itemsize)
    return _first_fit("shifted_cosine_kernel", cands, est, smem_limit, f"L1={l1} L2={l2} C={c}")


def plan_sinkhorn_iterations(l1p: int, l2p: int, smem_limit: int = DEFAULT_SMEM, *,
                             num_warps: int | None = None) -> TilePlan:
    """Tiles of ``kernels.sinkhorn_iterations`` for a padded L1p x L2p kernel matrix: row blocks of
    ``ROW_BLOCK_VALUES`` float32 values (registers, not shared memory), ``num_warps`` (default 8 for a block of
    8192 values or more, else 4) per pair, one stage (nothing to pipeline); where the column sums' scratch does
    not fit, fewer warps."""
    block_r = max(1, min(l1p, ROW_BLOCK_VALUES // l2p))
    warps = num_warps or (8 if block_r * l2p >= 8192 else 4)
    cands = [(block_r, l2p, 0, 1, w) for w in _halvings(warps, 1)]
    est = lambda bm, bn, bk, st, w: iteration_smem(bn, w)
    return _first_fit("sinkhorn_iterations", cands, est, smem_limit, f"L1p={l1p} L2p={l2p}")
