"""How far does iterating Sinkhorn on K rounded to bfloat16 move sim(X, Y)? (float64 NumPy, any machine)

    python bench/probes/sinkhorn_bf16_precision.py --out bench/results/sinkhorn_bf16_precision_cpu.txt
    python bench/probes/sinkhorn_bf16_precision.py --quick --out /tmp/sinkhorn_bf16_precision.md   # a check

The opt-in kernel ``kernels.sinkhorn_score(..., bf16=True)`` runs the 50 scaling iterations on bfloat16 K and takes
the score sum_ij u_i K_ij v_j S_ij with that same K and the exact S. This script compares, per token-set shape, the
similarity of that scheme (``same_k``) and of one that balances on bfloat16 K but sums with the float32 K
(``mixed_k``) against the float64 reference, over random token sets whose cosines span [-1, 1]: the worst
|difference| of 20 sets each. The bound asked of the kernel is 1e-3.
"""
from __future__ import annotations

import argparse
import os
import sys

import ml_dtypes
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import write_text  # noqa: E402

EPS, N_ITER, SETS = 0.05, 50, 20
SHAPES = [(256, 4096), (16, 64), (64, 128)]


def similarity(s, k_iter, k_sum):
    l1, l2 = s.shape
    v = np.ones(l2)
    for _ in range(N_ITER):
        u = (1 / l1) / (k_iter @ v)
        v = (1 / l2) / (k_iter.T @ u)
    return (np.clip(np.sum(u[:, None] * k_sum * v[None, :] * s), -1, 1) + 1) / 2


def token_sets(rng, length, channels, trial):
    """Unit tokens sharing a few directions (so cosines are spread), or a noisy copy of X as Y."""
    base = rng.normal(size=(8, channels))
    mix = rng.uniform(0, 3)
    x = rng.normal(size=(length, 8)) @ base * mix + rng.normal(size=(length, channels))
    y = rng.normal(size=(length, 8)) @ base * mix + rng.normal(size=(length, channels))
    if trial % 2:
        y = x + rng.normal(size=x.shape) * rng.uniform(0, 2)
    unit = lambda t: t / np.linalg.norm(t, axis=1, keepdims=True)
    return unit(x), unit(y)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one small shape, 2 sets: a check of the script")
    ap.add_argument("--out", default=None, help="also write the table here")
    args = ap.parse_args(argv)
    shapes, sets = ([(16, 64)], 2) if args.quick else (SHAPES, SETS)
    rng = np.random.default_rng(0)
    lines = [f"float64 NumPy, eps {EPS}, {N_ITER} iterations, {sets} random token sets per shape",
             "| L | C | max abs diff, same_k | max abs diff, mixed_k | cosine range |", "|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for length, channels in shapes:
        same = mixed = 0.0
        lo, hi = 1.0, -1.0
        for trial in range(sets):
            x, y = token_sets(rng, length, channels, trial)
            s = x @ y.T
            k = np.exp((s - s.max(-1, keepdims=True)) / EPS)
            k16 = k.astype(np.float32).astype(ml_dtypes.bfloat16).astype(np.float64)
            ref = similarity(s, k, k)
            same = max(same, abs(similarity(s, k16, k16) - ref))
            mixed = max(mixed, abs(similarity(s, k16, k) - ref))
            lo, hi = min(lo, s.min()), max(hi, s.max())
        lines.append(f"| {length} | {channels} | {same:.2e} | {mixed:.2e} | [{lo:.2f}, {hi:.2f}] |")
        print(lines[-1], flush=True)
    write_text(args.out, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
