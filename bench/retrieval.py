"""Benchmark efn_jax.retrieve against the key-read floor and a plain ``q @ K.T`` + ``lax.top_k``.

    python bench/retrieval.py --out bench/results/retrieval.json          # GPU
    python bench/retrieval.py --quick                                      # CPU smoke check

Floor = N * d * bytes(key) / measured copy bandwidth (reading every key once). The bank is keys-only for
this benchmark: tokens are stored with shape (1, 1) because retrieval never reads them (a 1e6-row bank
with 4096-channel tokens would not fit). Rollouts are 100 steps long, each with its own random
instruction; the instruction filter keeps 32 rollouts.
"""
from __future__ import annotations

import argparse
import functools

import jax
import jax.numpy as jnp

from _util import copy_bandwidth_gbs, device_name, table, time_fn, write_json
from efn_jax import RetrievalConfig, bank as bank_lib, retrieve

SLOT = 100
D_L = 64


def synthetic_bank(n_rows: int, dim: int, dtype, rng):
    rollouts = n_rows // SLOT
    bank = bank_lib.create(rollouts * SLOT, (1, 1), (1, 1), D_L, rollouts)
    k1, k2, k3 = jax.random.split(rng, 3)
    keys = jax.random.normal(k1, (rollouts * SLOT, dim), jnp.float32)
    keys = (keys / jnp.linalg.norm(keys, axis=-1, keepdims=True)).astype(dtype)
    rows = jnp.arange(rollouts * SLOT)
    step = rows % SLOT
    length = jax.random.randint(k2, (rollouts,), SLOT // 2, SLOT + 1)
    valid = step < length[rows // SLOT]
    return bank.replace(
        keys=keys, valid=valid, step_idx=step.astype(jnp.int32), rollout_id=(rows // SLOT).astype(jnp.int32),
        successor=jnp.where(step + 1 < length[rows // SLOT], rows + 1, -1).astype(jnp.int32),
        rollout_instruction=jax.random.normal(k3, (rollouts, D_L)), rollout_length=length.astype(jnp.int32),
        rollout_valid=jnp.ones(rollouts, bool), rollout_success=jnp.ones(rollouts, bool),
        rollout_uid=jnp.arange(rollouts, dtype=jnp.int32))


def plain_topk(keys, queries, k=16):
    scores = jnp.einsum("qd,nd->qn", queries.astype(keys.dtype), keys, preferred_element_type=jnp.float32)
    return jax.lax.top_k(scores, k)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU check")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    sizes = [10_000] if args.quick else [10_000, 100_000, 1_000_000]
    dims = [64] if args.quick else [256, 4096]
    queries_list = [1, 4] if args.quick else [1, 256]
    bw = copy_bandwidth_gbs(1 << 26 if args.quick else 1 << 31)
    cfg = RetrievalConfig(k=16)
    rows = []
    rng = jax.random.key(0)
    for n in sizes:
        for d in dims:
            for dtype in (jnp.bfloat16, jnp.float32):
                bank = synthetic_bank(n, d, dtype, rng)
                n_eff = bank.capacity
                floor_ms = n_eff * d * jnp.dtype(dtype).itemsize / (bw * 1e9) * 1e3
                for q in queries_list:
                    kq, kl, ks = jax.random.split(jax.random.fold_in(rng, q), 3)
                    query = jax.random.normal(kq, (q, d))
                    instr = bank.rollout_instruction[jax.random.randint(kl, (q,), 0, bank.max_rollouts)]
                    fn = jax.jit(functools.partial(retrieve, config=cfg))
                    t_ret = time_fn(fn, bank, query, instr, ks)
                    t_plain = time_fn(jax.jit(plain_topk), bank.keys, query)
                    rows.append(dict(N=n_eff, d=d, dtype=jnp.dtype(dtype).name, queries=q, floor_ms=floor_ms,
                                     retrieve_ms=t_ret, plain_topk_ms=t_plain,
                                     retrieve_x_floor=t_ret / floor_ms, plain_x_floor=t_plain / floor_ms))
                del bank
    cols = ["N", "d", "dtype", "queries", "floor_ms", "retrieve_ms", "plain_topk_ms", "retrieve_x_floor",
            "plain_x_floor"]
    print(f"device: {device_name()}; copy bandwidth {bw:.0f} GB/s (read+write)")
    print(table(rows, cols))
    write_json(args.out, dict(device=device_name(), copy_bandwidth_gbs=bw, rows=rows))


if __name__ == "__main__":
    main()
