"""One actor step's replay insert into a FULL buffer of EFN's default rows: brax's UniformSamplingQueue (rolls the
whole buffer, then writes at its end) against efn_jax.learning.replay.RingReplay (overwrites the oldest rows in place).

    python bench/probes/replay_insert.py --out $OUT/replay_insert.json --md $OUT/replay_insert.md
    python bench/probes/replay_insert.py --quick --out /tmp/replay_insert.json     # CPU check of the script

Floor: reading the batch and writing its rows once, 2 x n_envs x row bytes / the measured device-to-device
bandwidth (bench/_util.copy_bandwidth_gbs, which counts bytes read plus written). Each insert is jitted with the
buffer donated, as in the training epoch.
"""
from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
from brax.training import replay_buffers

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import copy_bandwidth_gbs, device_name, table, time_fn, write_json, write_text  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax.learning.replay import RingReplay  # noqa: E402
from efn_jax.running.trainer import Trainer  # noqa: E402


def full_state(buffer, row_floats: int):
    state = buffer.init(jax.random.key(0))
    capacity = state.data.shape[0]
    return state.replace(data=jnp.ones((capacity, row_floats), jnp.float32),
                         insert_position=jnp.asarray(capacity, jnp.int32))


def measure(capacity: int, num_envs: int, reps: int, bandwidth_bytes: int = 1 << 30) -> list[dict]:
    cfg = config_lib.default().replace(sac=dict(replay_capacity=capacity), train=dict(num_envs=num_envs))
    template = Trainer(cfg, None, None).replay_buffer  # the training replay's row layout
    row_floats = template._data_shape[1]
    one_row = jax.tree.map(lambda x: x[0], template._unflatten_fn(jnp.zeros((1, row_floats))))
    batch = jax.tree.map(lambda x: jnp.ones((num_envs, *x.shape), x.dtype), one_row)
    bw = copy_bandwidth_gbs(bandwidth_bytes)
    floor_ms = 1e3 * 2 * num_envs * row_floats * 4 / (bw * 1e9)  # read the batch, write its rows
    rows = []
    for name, cls in (("brax UniformSamplingQueue", replay_buffers.UniformSamplingQueue), ("RingReplay", RingReplay)):
        buffer = cls(capacity, one_row, cfg.sac.batch_size)
        insert = jax.jit(buffer.insert, donate_argnums=0)
        state = full_state(buffer, row_floats)
        holder = {"s": state}

        def step():
            holder["s"] = insert(holder["s"], batch)
            return holder["s"].insert_position

        ms = time_fn(step, reps=reps)
        rows.append(dict(buffer=name, capacity=capacity, num_envs=num_envs, row_bytes=row_floats * 4,
                         buffer_gb=round(capacity * row_floats * 4 / 1e9, 3), insert_ms=ms, floor_ms=floor_ms,
                         x_floor=ms / floor_ms))
        holder.clear()  # frees the buffer before the next one is allocated
        del state
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--capacity", type=int, default=None, help="rows (default: the default preset's 200,000)")
    p.add_argument("--num_envs", default="256,1024,4096")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--md", default=None)
    args = p.parse_args(argv)
    capacity = args.capacity or (2_048 if args.quick else config_lib.default().sac.replay_capacity)
    sizes = [8] if args.quick else [int(n) for n in args.num_envs.split(",")]
    rows = [r for n in sizes for r in measure(capacity, n, reps=3 if args.quick else 20,
                                              bandwidth_bytes=1 << 24 if args.quick else 1 << 30)]
    columns = ["buffer", "num_envs", "buffer_gb", "insert_ms", "floor_ms", "x_floor"]
    md = f"**Replay insert into a full buffer** — {device_name()}\n\n" + table(rows, columns)
    print(md)
    write_json(args.out, dict(device=device_name(), rows=rows))
    write_text(args.md, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
