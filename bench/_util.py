"""The helpers every benchmark shares: the compilation cache, the device name, timing, tables and output files.

Scripts in ``bench/`` import it as ``_util`` (``python bench/X.py`` puts ``bench/`` on ``sys.path``); the probes in
``bench/probes/`` put ``bench/`` on ``sys.path`` first.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp

# the persistent compilation cache: $JAX_COMPILATION_CACHE_DIR when set, else .jax_cache at the repo root
CACHE_DIR = (os.environ.get("JAX_COMPILATION_CACHE_DIR")
             or os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache"))


# ----------------------------------------------------------------------------------------------- compilation cache
def add_cache_argument(parser) -> None:
    parser.add_argument("--cache_dir", default=CACHE_DIR, help="persistent XLA compilation cache ('' to disable)")


def add_run_arguments(parser, repeats: bool = True) -> None:
    """The flags every timing script shares: --repeats, --quick, --out, --md and the compilation cache."""
    if repeats:
        parser.add_argument("--repeats", type=int, default=None, help="timed calls, best kept (default 3; quick: 1)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU check of the script")
    parser.add_argument("--out", default=None, help="JSON output path")
    parser.add_argument("--md", default=None, help="Markdown table path")
    add_cache_argument(parser)


def site_probe_parser(description: str, episodes: int, quick: str) -> argparse.ArgumentParser:
    """The flags the held-out-site probes share: --suite, --episodes (of the base policy), --demos (per task and
    site), --sites (the first N held-out sites), --seed, --out and --quick (``quick``: what it shrinks)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--suite", default="object")
    p.add_argument("--episodes", type=int, default=episodes, help="base-policy episodes")
    p.add_argument("--demos", type=int, default=4, help="demonstrations per task and site")
    p.add_argument("--sites", type=int, default=4, help="the first N held-out sites")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", default=None)
    p.add_argument("--quick", action="store_true", help=quick)
    return p


def held_out_sites(args) -> tuple[tuple[int, int], dict]:
    """The probe's sites (the first ``args.sites`` held-out ones) and the env options (30-decision episodes under
    --quick), for ``envs.spec(suite, sites=sites, **options)``."""
    import envs

    return (envs.HELD_OUT_SITES[0], args.sites), ({"horizon": 30} if args.quick else {})


def use_compilation_cache(path: str, min_compile_secs: float = 2.0) -> str | None:
    """Persist compiled programs under ``path`` (nothing when empty): a rerun skips the compiles. Returns a note
    saying whether the cache held programs already (compile times are then cache hits), or None."""
    if not path:
        return None
    had = os.path.isdir(path) and bool(os.listdir(path))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_secs)
    return (f"persistent compilation cache {path} was {'NOT empty' if had else 'empty'} at start"
            + (": compile times may be cache hits." if had else "."))


# ----------------------------------------------------------------------------------------------- device
def git_commit() -> str:
    """The repository's commit (short hash, "+changes" when the tree differs from it), or "unknown"."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        run = lambda *a: subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, check=True).stdout
        dirty = run("status", "--porcelain", "--untracked-files=no").strip()
        return run("rev-parse", "--short", "HEAD").strip() + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def device_name() -> str:
    """The first device as ``efn_jax.learning.sharding.device_name`` names it ('gpu NVIDIA H200', 'cpu'), with the jax
    version."""
    from efn_jax.learning.sharding import device_name as name

    return f"{name()} (jax {jax.__version__})"


def device_kind() -> str:
    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform)


# ----------------------------------------------------------------------------------------------- timing
def time_fn(fn, *args, warmup: int = 3, reps: int = 20) -> float:
    """Median wall time in ms of ``fn(*args)`` (already jitted), each call synchronised."""
    return latency_ms(fn, args, warmup, reps)["median_ms"]


def timed_calls(fn, seconds: float, min_calls: int = 2, max_calls: int = 1000) -> list[float]:
    """Calls ``fn()`` (which blocks) until ``seconds`` have passed (at least ``min_calls``); per-call seconds."""
    times, start = [], time.perf_counter()
    while len(times) < min_calls or (time.perf_counter() - start < seconds and len(times) < max_calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def median_ms(fn, *args, seconds: float = 0.5, warmup: int = 2) -> float:
    """Median ms per synchronised call of the jitted ``fn(*args)`` for about ``seconds`` (untimed warm-ups
    first; the first compiles)."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    return 1e3 * statistics.median(timed_calls(lambda: jax.block_until_ready(fn(*args)), seconds, min_calls=5,
                                               max_calls=200))


def latency_ms(fn, args, warmup: int, iters: int) -> dict:
    """Latency of ``fn(*args)`` per synchronised call (ms): ``warmup`` untimed calls, then ``iters`` timed ones;
    their mean, median, 90th percentile and minimum."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(1e3 * (time.perf_counter() - start))
    times.sort()
    return {"mean_ms": statistics.fmean(times), "median_ms": statistics.median(times),
            "p90_ms": times[max(0, math.ceil(0.9 * len(times)) - 1)], "min_ms": times[0]}


def aot(jitted, *args):
    """(compiled, seconds) for ``jitted`` lowered on ``args`` (static args included; call it without them)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def copy_bandwidth_gbs(nbytes: int = 1 << 30) -> float:
    """Device-to-device bandwidth (GB/s) of x -> x + 1 over ``nbytes``, counting bytes read plus written."""
    n = nbytes // 4
    x = jnp.arange(n, dtype=jnp.float32)
    f = jax.jit(lambda a: a + 1.0)
    ms = time_fn(f, x, reps=10)
    return 2 * n * 4 / (ms * 1e-3) / 1e9


# ----------------------------------------------------------------------------------------------- tables and files
def fmt(v, digits: int = 3) -> str:
    """A number for a table: None as '—', thousands with separators, else ``digits`` significant digits."""
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float) and v != v:
        return "nan"
    if abs(v) >= 1000:
        return f"{v:,.0f}"
    return f"{v:.{digits}g}"


def table(rows: list[dict], columns: list[str]) -> str:
    """A Markdown table of ``rows`` restricted to ``columns``; floats get 3 significant digits."""
    cell = lambda v: fmt(v) if isinstance(v, float) else str(v)
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(out)


def write_json(path: str | None, payload: dict) -> None:
    """Writes ``payload`` as indented JSON to ``path`` (nothing when it is None or empty)."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(payload, f, indent=1)


def write_text(path: str | None, text: str) -> None:
    """Writes ``text`` (a trailing newline added) to ``path`` (nothing when it is None or empty)."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            f.write(text.rstrip("\n") + "\n")


def scratch_dir(prefix: str) -> str:
    """A fresh temporary directory (for the offline bank of a --quick run, which must not land in runs/)."""
    return tempfile.mkdtemp(prefix=prefix)


class Failures:
    """Collects the measurements that raised, each printed with its traceback when it happens, so that a
    script can finish the others, write what it measured, and then exit non-zero (``exit_code``)."""

    def __init__(self):
        self.items: list[str] = []

    def run(self, name: str, fn, *args):
        """``fn(*args)``, or None when it raised (recorded under ``name``)."""
        import traceback

        try:
            return fn(*args)
        except Exception as e:  # noqa: BLE001 - recorded, printed and turned into the exit status
            traceback.print_exc()
            self.items.append(f"{name}: {type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}")
            print(f"  {name} FAILED: {self.items[-1]}", flush=True)
            return None

    def exit_code(self) -> int:
        if self.items:
            print(f"{len(self.items)} measurement(s) failed:\n  " + "\n  ".join(self.items), flush=True)
        return 1 if self.items else 0
