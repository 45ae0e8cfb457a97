"""Benchmark efn_jax.sinkhorn_similarity (50 iterations, eps 0.05) per method against ott-jax's Sinkhorn with the
same fixed iterations on the same inputs, and against the floor.

    python bench/similarity.py --out bench/results/similarity.json        # GPU (writes .json and .txt)
    python bench/similarity.py --quick --out /tmp/similarity.json          # CPU check of the script

Methods: ``log`` (log-domain, the reference), ``exp`` (scaling form on the row-shifted kernel, XLA, the
default), ``pallas`` (the two GPU kernels of efn_jax.retrieval.kernels; ``pallas_interpret`` under --quick), and for the
first case the pallas variants ``pallas_c128`` (the iteration kernel on 128 pairs per launch, so that K fits
the L2 cache), ``pallas_r2w16`` (2 of the 4 row blocks of K kept in registers, 16 warps per pair), both, and
``pallas_bf16*`` (the iterations on K rounded to bfloat16, packed two to a register: all 4 blocks on chip with 8
or 16 warps, or 2 of them with 16). ``--first_only`` runs the first case alone. The two kernels' tiles (the
``efn_jax.retrieval.tiles`` plan for this device's shared memory; the variants change only warps and resident blocks) are
printed and recorded per case as ``pallas_plan``.
Floor = max(reading both inputs once at the measured
copy bandwidth, the S matmuls at peak TF32). ``max_diff_*`` is the largest |sim - sim_log| over the batch;
ott-jax (dev extra) is skipped with a note when it is not installed. A method that fails (e.g. a kernel that does
not lower on this device) is reported with its traceback, the others are still measured and written, and the script
exits with status 1.
"""
from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import sys

import jax
import jax.numpy as jnp

from _util import Failures, copy_bandwidth_gbs, device_name, table, time_fn, write_json, write_text
from efn_jax import sinkhorn_similarity, token_cosine_matrix

try:  # the Pallas path is optional: without it (no Triton backend in this jax) its columns stay empty
    from efn_jax.retrieval import kernels
except ImportError as e:
    kernels = None
    print(f"efn_jax.retrieval.kernels unavailable ({e}); the pallas columns stay empty")

PEAK_TF32_TFLOPS = 395.0  # half the dense bf16 peak of an H100/H200; only for the matmul floor


def ott_similarity(n_iter):
    from ott.geometry import costs, pointcloud
    from ott.problems.linear import linear_problem
    from ott.solvers.linear import sinkhorn

    solver = sinkhorn.Sinkhorn(min_iterations=n_iter, max_iterations=n_iter, threshold=-1.0, inner_iterations=1)

    def one(x, y):
        geom = pointcloud.PointCloud(x, y, cost_fn=costs.Cosine(), epsilon=0.05)
        plan = solver(linear_problem.LinearProblem(geom)).matrix
        return 0.5 * (jnp.clip(jnp.sum(plan * token_cosine_matrix(x, y)), -1, 1) + 1)

    return jax.jit(jax.vmap(one))


def methods(quick: bool, first: bool):
    pallas = "pallas_interpret" if quick else "pallas"
    out = {m: jax.jit(functools.partial(sinkhorn_similarity, method=m)) for m in ("log", "exp", pallas)}
    if first and not quick and kernels is not None:
        for name, kw in (("pallas_c128", dict(pair_chunk=128)), ("pallas_r2w16", dict(resident=2, num_warps=16)),
                         ("pallas_c128_r2w16", dict(pair_chunk=128, resident=2, num_warps=16)),
                         ("pallas_bf16", dict(bf16=True)), ("pallas_bf16w16", dict(bf16=True, num_warps=16)),
                         ("pallas_bf16r2w16", dict(bf16=True, resident=2, num_warps=16))):
            score = functools.partial(kernels.sinkhorn_score, eps=0.05, n_iter=50, **kw)
            out[name] = jax.jit(lambda x, y, f=score: 0.5 * (jnp.clip(f(x, y), -1.0, 1.0) + 1.0))
    return out


def kernel_plans(length: int, channels: int, interpret: bool) -> str | None:
    """The tiles (``efn_jax.retrieval.tiles``) the two Sinkhorn kernels run for pairs of ``length`` tokens on this device."""
    if kernels is None:
        return None
    from efn_jax.retrieval import tiles

    limit = tiles.device_smem_limit(interpret=interpret)
    padded = max(16, tiles.pow2(length))
    return (f"{tiles.plan_cosine_kernel(length, length, channels, limit)}; "
            f"{tiles.plan_sinkhorn_iterations(padded, padded, limit)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one tiny case, for a CPU check of the script")
    ap.add_argument("--out", default=None, help="JSON path; the table goes next to it as .txt")
    ap.add_argument("--first_only", action="store_true", help="only the 256 pairs of 256 x 4096 tokens")
    args = ap.parse_args()
    cases = [(8, 16, 64)] if args.quick else [(256, 256, 4096), (256, 16, 64), (1024, 16, 64), (1024, 64, 128)]
    cases = cases[:1] if args.first_only else cases
    bw = copy_bandwidth_gbs(1 << 26 if args.quick else 1 << 31)
    have_ott = importlib.util.find_spec("ott") is not None
    if not have_ott:
        print("ott-jax is not installed (pip install -e '.[dev]'): its column stays empty")
    rows, names, failures = [], [], Failures()
    for i, (batch, length, channels) in enumerate(cases):
        kx, ky = jax.random.split(jax.random.key(length * channels + batch))
        x = jax.random.normal(kx, (batch, length, channels))
        y = x + jax.random.normal(ky, x.shape)
        read_ms = 2 * x.size * 4 / (bw * 1e9) * 1e3
        mm_ms = 2 * batch * length * length * channels / (PEAK_TF32_TFLOPS * 1e12) * 1e3
        row = dict(pairs=batch, L=length, C=channels, floor_ms=max(read_ms, mm_ms), read_floor_ms=read_ms,
                   matmul_floor_ms=mm_ms)
        print(f"pairs={batch} L={length} C={channels}", flush=True)
        if (plans := kernel_plans(length, channels, interpret=args.quick)) is not None:
            row["pallas_plan"] = plans
            print(f"  pallas tiles: {plans}", flush=True)
        ref = None
        for name, fn in methods(args.quick, i == 0).items():
            def measure(fn=fn, name=name):
                out = fn(x, y)
                row[f"{name}_ms"] = time_fn(fn, x, y)
                return out

            out = failures.run(f"pairs={batch} L={length} C={channels} {name}", measure)
            if out is None:
                continue
            ref = out if name == "log" else ref
            row[f"max_diff_{name}"] = float(jnp.max(jnp.abs(out - ref)))
            names += [name] if name not in names else []
        if have_ott:
            ott_fn = ott_similarity(50)
            row["ott_ms"] = time_fn(ott_fn, x, y, reps=5)
            row["max_diff_ott"] = float(jnp.max(jnp.abs(ott_fn(x, y) - ref)))
            for name in names:
                if f"{name}_ms" in row:
                    row[f"ott_over_{name}"] = row["ott_ms"] / row[f"{name}_ms"]
        for name in names:
            if f"{name}_ms" in row:
                row[f"{name}_x_floor"] = row[f"{name}_ms"] / row["floor_ms"]
        rows.append(row)
        print(f"  {', '.join(f'{k} {v:.3g}' for k, v in row.items() if k.endswith('_ms'))}", flush=True)
        write_json(args.out, dict(device=device_name(), copy_bandwidth_gbs=bw, rows=rows,
                                  failures=failures.items))  # a cut run keeps its rows
    fast = [n for n in names if n != "log"]
    cols = (["pairs", "L", "C", "floor_ms", "ott_ms"] + [f"{n}_ms" for n in names]
            + [f"ott_over_{n}" for n in fast] + [f"{n}_x_floor" for n in fast]
            + [f"max_diff_{n}" for n in fast] + ["max_diff_ott"])
    text = (f"device: {device_name()}; copy bandwidth {bw:.0f} GB/s; 50 iterations, eps 0.05, float32; "
            f"max_diff_* = max |sim - sim_log|\n" + table(rows, cols))
    text += "".join(f"\ntiles at pairs={r['pairs']} L={r['L']} C={r['C']}: {r['pallas_plan']}" for r in rows
                    if "pallas_plan" in r)
    if failures.items:
        text += "\n\nFailed:\n" + "\n".join(f"- {item}" for item in failures.items)
    print(text)  # the JSON already holds every row (written after each case)
    if args.out:
        write_text(os.path.splitext(args.out)[0] + ".txt", text)
    return failures.exit_code()


if __name__ == "__main__":
    sys.exit(main())
