"""Shared helpers for the GPU benchmarks: timing, the device's measured copy bandwidth, tables."""
from __future__ import annotations

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CACHE_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")


def add_cache_argument(parser) -> None:
    parser.add_argument("--cache_dir", default=CACHE_DIR, help="persistent XLA compilation cache ('' to disable)")


def use_compilation_cache(path: str, min_compile_secs: float = 2.0) -> None:
    """Persist compiled programs under ``path`` (nothing when empty): a rerun skips the compiles."""
    if path:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_secs)


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)} (jax {jax.__version__})"


def time_fn(fn, *args, warmup: int = 3, reps: int = 20) -> float:
    """Median wall time in ms of ``fn(*args)`` (already jitted), each call synchronised."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        samples.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(samples))


def copy_bandwidth_gbs(nbytes: int = 1 << 30) -> float:
    """Device-to-device bandwidth (GB/s) of x -> x + 1 over ``nbytes``, counting bytes read plus written."""
    n = nbytes // 4
    x = jnp.arange(n, dtype=jnp.float32)
    f = jax.jit(lambda a: a + 1.0)
    ms = time_fn(f, x, reps=10)
    return 2 * n * 4 / (ms * 1e-3) / 1e9


def table(rows: list[dict], columns: list[str]) -> str:
    """A Markdown table of ``rows`` restricted to ``columns``; floats get 3 significant decimals."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
        return str(v)

    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(out)


def write_json(path: str | None, payload: dict) -> None:
    """Writes ``payload`` as indented JSON to ``path`` (nothing when it is None or empty)."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(payload, f, indent=1)
