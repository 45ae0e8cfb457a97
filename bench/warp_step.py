"""MJX's Warp backend (``impl='warp'``) against its JAX backend on our tabletop scene, in one run.

    python bench/warp_step.py --out bench/results/warp_step.json --md bench/results/warp_step.md     # GPU
    python bench/warp_step.py --quick --out /tmp/warp_step.json                                      # CPU check

Both backends step the same ``mujoco.MjModel`` (``envs.scene``) from the same states: the suite env's reset, then
one decision of the frozen base policy, so the gripper is moving and the objects rest on the table with their
contacts. Each row times a jitted ``lax.scan`` of ``jax.vmap(mjx.step)`` over ``--physics_steps`` steps (controls
held), best of ``--repeats`` after a compile run. Warp gets the JAX backend's own constraint and contact budgets
(``njmax`` = its nefc per world, ``naconmax`` = its ncon per world x envs), so neither drops a constraint. The
agreement column is the largest |qpos| difference between the two backends after the timed steps: float32
contact solvers diverge slowly, so this says "same scene", not "same trajectory".

Warp needs ``warp-lang`` (mujoco-mjx 3.17's ``[warp]`` extra pins 1.18.0; not a project dependency). Without it
the warp rows say why they are missing and the JAX rows are still measured.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MJX_WARP_ENABLED", "true")  # before mujoco.mjx is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from mujoco import mjx  # noqa: E402

import envs  # noqa: E402
from _util import add_run_arguments, device_name, table, use_compilation_cache, write_json, write_text  # noqa: E402


def start_states(suite: str, num_envs: int):
    """Batched JAX-backend ``mjx.Data`` after a reset and one base-policy decision."""
    spec = envs.spec(suite)
    env, policy = spec.make_env(num_envs), spec.policy

    def first(key):
        state = env.reset(key)
        keys = jax.random.split(jax.random.fold_in(key, 1), num_envs)
        return env.step(state, policy.decode(jax.vmap(policy.latent_action)(state, keys))).pipeline_state

    return env.unwrapped.scene, jax.jit(first)(jax.random.key(0))


def as_warp_data(num_envs: int, data):
    """The same states as Warp-backend ``mjx.Data`` with the envs' budgets (``envs.scene.make_data``), and those."""
    template = envs.scene.make_data(envs.scene.load_model(impl="warp"), num_envs)
    fresh = jax.vmap(lambda _: template)(jnp.arange(num_envs))
    fields = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "time", "qacc_warmstart")
    return jax.jit(lambda f, d: f.replace(**{k: getattr(d, k) for k in fields}))(fresh, data), dict(
        njmax=template._impl.njmax, naconmax=template._impl.naconmax)


def rollout(model, steps: int):
    step = jax.vmap(mjx.step, in_axes=(None, 0))
    return jax.jit(lambda d: jax.lax.scan(lambda x, _: (step(model, x), None), d, None, length=steps)[0])


def timed(fn, data, repeats: int) -> tuple[float, float, object]:
    """(compile + first call s, best of ``repeats`` calls s, the output of the last call)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(data))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(data))
        best = min(best, time.perf_counter() - t)
    return first, best, out


def measure(suite: str, num_envs: int, physics_steps: int, repeats: int, warp_missing: str | None) -> dict:
    scene, data = start_states(suite, num_envs)
    n = num_envs * physics_steps
    first, best, out_jax = timed(rollout(scene.mjx_model, physics_steps), data, repeats)
    row = dict(num_envs=num_envs, physics_steps=physics_steps, jax_sps=n / best, jax_compile_s=first - best)
    if warp_missing:
        return dict(row, warp=warp_missing)
    warp_model = envs.scene.load_model(impl="warp").mjx_model  # as the envs run it (no overflow printf)
    warp_data, budgets = as_warp_data(num_envs, data)
    first, best, out_warp = timed(rollout(warp_model, physics_steps), warp_data, repeats)
    return dict(row, **budgets, warp_sps=n / best, warp_compile_s=first - best, warp_over_jax=n / best / row["jax_sps"],
                max_qpos_diff=float(jnp.max(jnp.abs(out_warp.qpos - out_jax.qpos))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="spatial")
    ap.add_argument("--num_envs", type=int, nargs="+", default=None, help="default 256 1024 4096 (quick: 4)")
    ap.add_argument("--physics_steps", type=int, default=None, help="physics steps per timed call (16 = 1 "
                    "decision; default 160, quick: 16)")
    add_run_arguments(ap)
    args = ap.parse_args(argv)
    q = args.quick
    args.num_envs = args.num_envs or ([4] if q else [256, 1024, 4096])
    args.physics_steps = args.physics_steps or (16 if q else 160)
    args.repeats = args.repeats or (1 if q else 3)
    use_compilation_cache(args.cache_dir)
    missing = envs.scene.warp_missing()
    device = device_name()
    print(f"device: {device}; warp: {missing or 'available'}", flush=True)
    rows = []
    for n in args.num_envs:
        rows.append(measure(args.suite, n, args.physics_steps, args.repeats, missing))
        print("   ", rows[-1], flush=True)
        write_json(args.out, dict(device=device, suite=args.suite, args=vars(args), rows=rows))
    text = (f"**MJX backends on our scene** — {device}, suite `{args.suite}`, {args.physics_steps} physics steps "
            f"per timed call, best of {args.repeats}\n\n" + table(rows, [
                "num_envs", "jax_sps", "warp_sps", "warp_over_jax", "jax_compile_s", "warp_compile_s",
                "max_qpos_diff", "njmax", "naconmax"] + (["warp"] if missing else [])) +
            "\n\n- sps = physics steps per second summed over envs; compile excluded.\n")
    print("\n" + text)
    write_text(args.md, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
