"""Env throughput with the base policy and token encoder in the loop, next to raw MJX stepping.

    python bench/env_throughput.py --out bench/results/env_throughput.json --md bench/results/env_throughput.md
    python bench/env_throughput.py --quick --out /tmp/env_throughput.json             # CPU check of the script
    XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL python bench/env_throughput.py --loops raw
                                                                     # MJX's solver loops as CUDA-graph nodes

For each batch size it times (a) the full loop used by training/eval: `make_batched` (VmapWrapper +
fresh-key auto-reset) stepping decisions decoded from the base policy's latent actions (tokens are
computed by the env as its observation), and (b) raw ``jax.vmap(mjx.step)`` scanned over the same
number of physics steps of the same model. Prints a Markdown table with physics steps/s and
decision steps/s for both, and their ratio; writes JSON to --out and the table to --md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
from mujoco import mjx

import envs
from _util import add_run_arguments, device_kind, device_name, use_compilation_cache, write_json, write_text


def env_loop(env, decisions: int):
    """Jitted scan of `decisions` decision steps of a batched env driven by the base policy."""
    policy = env.base_policy

    def one(state, key):
        keys = jax.random.split(key, state.done.shape[0])
        latent = jax.vmap(policy.latent_action)(state, keys)
        return env.step(state, policy.decode(latent)), None

    def run(state, key):
        return jax.lax.scan(one, state, jax.random.split(key, decisions))[0]

    return jax.jit(run)


def raw_loop(model, physics_steps: int):
    """Jitted scan of `physics_steps` raw ``jax.vmap(mjx.step)`` calls (controls held fixed)."""
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(data):
        return jax.lax.scan(lambda d, _: (step(model, d), None), data, None, length=physics_steps)[0]

    return jax.jit(run)


def _time(fn, args, repeats: int) -> tuple[float, float]:
    """(compile + first run seconds, best of `repeats` timed runs in seconds)."""
    t = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return first, best


def measure(suite: str, num_envs: int, decisions: int, repeats: int, loops: str = "both") -> dict:
    """Times the env loop and/or the raw loop (``loops``: both | env | raw); a skipped loop's figures are NaN."""
    spec = envs.spec(suite)
    env = spec.make_env(num_envs)
    inner = env.unwrapped
    per_decision = inner.action_tokens * inner.substeps
    state = jax.jit(env.reset)(jax.random.key(0))
    nan = (float("nan"), float("nan"))
    first_env, t_env = (_time(env_loop(env, decisions), (state, jax.random.key(1)), repeats)
                        if loops in ("both", "env") else nan)
    first_raw, t_raw = (_time(raw_loop(inner.scene.mjx_model, decisions * per_decision),
                              (state.pipeline_state,), repeats) if loops in ("both", "raw") else nan)
    n_dec = num_envs * decisions
    return dict(
        num_envs=num_envs, decisions=decisions, physics_per_decision=per_decision, loops=loops,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        env_decisions_per_s=n_dec / t_env, env_physics_per_s=n_dec * per_decision / t_env,
        raw_physics_per_s=n_dec * per_decision / t_raw, raw_decisions_per_s=n_dec / t_raw,
        ratio=t_raw / t_env, env_compile_s=first_env - t_env, raw_compile_s=first_raw - t_raw,
    )


def markdown(args, rows) -> str:
    lines = [f"Env throughput on {device_kind()} (suite {args.suite}, {rows[0]['physics_per_decision']} physics steps "
             "per decision)", "",
             "| envs | env decisions/s | env physics steps/s | raw mjx.step physics steps/s | env / raw |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['num_envs']} | {r['env_decisions_per_s']:,.0f} | {r['env_physics_per_s']:,.0f} | "
                     f"{r['raw_physics_per_s']:,.0f} | {100 * r['ratio']:.0f}% |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Env vs raw MJX throughput.")
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--num_envs", type=int, nargs="+", default=None, help="default 256 1024 4096 16384 (quick: 4)")
    parser.add_argument("--decisions", type=int, default=None, help="decision steps per timed call (default 20; "
                        "quick: 2)")
    parser.add_argument("--loops", default="both", choices=("both", "env", "raw"), help="which loops to time")
    add_run_arguments(parser)
    args = parser.parse_args(argv)
    q = args.quick
    args.num_envs = args.num_envs or ([4] if q else [256, 1024, 4096, 16384])
    args.decisions = args.decisions or (2 if q else 20)
    args.repeats = args.repeats or (1 if q else 3)
    use_compilation_cache(args.cache_dir)

    device = device_name()
    print(f"device: {device} | XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    rows = []
    for n in args.num_envs:
        rows.append(measure(args.suite, n, args.decisions, args.repeats, args.loops))
        r = rows[-1]
        print(f"{n} envs: env {r['env_physics_per_s']:.3g} physics/s, raw {r['raw_physics_per_s']:.3g} "
              f"(compile {r['env_compile_s']:.0f}s / {r['raw_compile_s']:.0f}s)", flush=True)
        # after every size, so a run cut short keeps what it measured
        write_json(args.out, dict(device=device, device_kind=device_kind(), jax=jax.__version__, suite=args.suite,
                                  rows=rows, argv=sys.argv[1:] if argv is None else list(argv)))
    text = markdown(args, rows)
    print("\n" + text)
    write_text(args.md, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
