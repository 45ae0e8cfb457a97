"""Success of the frozen base policy on every suite (deterministic seeds, one episode per env).

    python bench/base_success.py --episodes 1024 --num_envs 1024 --out bench/results/base_success.json
    python bench/base_success.py --quick --out /tmp/base_success.json     # CPU check of the script
    python bench/base_success.py --sites train --out bench/results/base_success_sites.json   # at the sites

Prints a Markdown table (suite, episodes, success % with its 95% Wilson interval, success-
conditioned mean decision steps and control steps) and the per-task breakdown, plus the JAX
device; writes the same numbers as JSON to --out and the tables to --md.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from _util import add_cache_argument, device_kind, device_name, use_compilation_cache, write_json, write_text
from efn_jax.metrics import wilson_interval


def make_runner(env, chunk: int):
    """Jitted (reset(keys), run(state, key, t0)) for a batched rollout of the base policy.

    `run` advances every env by `chunk` decisions and returns the per-decision done and success
    flags [chunk, B]; the step does not depend on the suite, so its compile is shared."""
    policy = env.base_policy

    def one(state, key):
        keys = jax.random.split(key, state.done.shape[0])
        action = jax.vmap(policy.control)(state, keys)
        nstate = jax.vmap(env.step)(state, action)
        return nstate, (nstate.done > 0.5, nstate.info["success"])

    def run(state, key, t0):
        keys = jax.vmap(lambda t: jax.random.fold_in(key, t))(t0 + jnp.arange(chunk))
        return jax.lax.scan(one, state, keys)

    return jax.jit(jax.vmap(env.reset)), jax.jit(run)


SITES = {"none": None, "train": envs.TRAIN_SITES, "heldout": envs.HELD_OUT_SITES}


def rollout_suite(suite: str, episodes: int, num_envs: int, seed: int, chunk: int, sites=None) -> dict:
    """Runs `episodes` episodes (in batches of `num_envs`) and returns per-episode outcomes; ``sites``: the
    deployment-site range (first, count) the episodes draw from, or None for the fixed scene."""
    env = envs.make(suite, **({} if sites is None else dict(sites=sites)))
    reset, run = make_runner(env, chunk)
    horizon = int(np.max(env.task_table.horizon[env.task_ids]))
    out = dict(task=[], success=[], steps=[])
    key = jax.random.key(seed)
    for b in range(math.ceil(episodes / num_envs)):
        k_reset, k_run = jax.random.split(jax.random.fold_in(key, b))
        n = min(num_envs, episodes - b * num_envs)
        state = reset(jax.random.split(k_reset, num_envs))
        first = np.full(num_envs, -1)
        succ = np.zeros(num_envs, bool)
        task = np.asarray(state.info["task_id"])
        for t0 in range(0, horizon, chunk):
            state, (done, ok) = run(state, k_run, t0)
            done, ok = np.asarray(done), np.asarray(ok)
            for i in range(done.shape[0]):
                new = done[i] & (first < 0)
                first[new] = t0 + i + 1
                succ[new] = ok[i][new]
            if np.all(first >= 0):
                break
        out["task"] += task[:n].tolist()
        out["success"] += succ[:n].tolist()
        out["steps"] += first[:n].tolist()
    return out


def summarize(name: str, res: dict, action_tokens: int) -> dict:
    """Success rate, Wilson interval and success-conditioned mean steps of a set of episodes."""
    succ = np.asarray(res["success"], bool)
    steps = np.asarray(res["steps"], float)
    n, k = len(succ), int(succ.sum())
    lo, hi = wilson_interval(k, n)
    mean_steps = float(steps[succ].mean()) if k else None
    return dict(name=name, episodes=n, successes=k, success=k / max(n, 1), ci95=[lo, hi],
                mean_steps_success=mean_steps,
                mean_control_steps_success=None if mean_steps is None else mean_steps * action_tokens)


def _row(s: dict) -> str:
    fmt = lambda x: "-" if x is None else f"{x:.1f}"
    return (f"| {s['name']} | {s['episodes']} | {100 * s['success']:.1f} "
            f"[{100 * s['ci95'][0]:.1f}, {100 * s['ci95'][1]:.1f}] | {fmt(s['mean_steps_success'])} | "
            f"{fmt(s['mean_control_steps_success'])} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Base-policy success per suite.")
    parser.add_argument("--suites", nargs="*", default=None, help="default: every suite (quick: spatial)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per suite (default 1024; quick: 4)")
    parser.add_argument("--num_envs", type=int, default=None, help="envs stepped in parallel (default 1024; quick: 4)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=10, help="decisions per jitted call")
    parser.add_argument("--sites", choices=tuple(SITES), default="none", help="deployment sites the episodes draw "
                        "from (envs.sites): none (the fixed scene), train or heldout")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU check of the script")
    parser.add_argument("--out", default=None, help="JSON output path")
    parser.add_argument("--md", default=None, help="Markdown tables path")
    add_cache_argument(parser)
    args = parser.parse_args(argv)
    q = args.quick
    args.suites = args.suites or (["spatial"] if q else list(envs.list_suites()))
    args.episodes = args.episodes or (4 if q else 1024)
    args.num_envs = args.num_envs or (4 if q else 1024)
    use_compilation_cache(args.cache_dir)

    device = device_name()
    print(f"device: {device}", flush=True)
    head = "| suite | episodes | success % [95% CI] | mean decision steps (success) | mean control steps (success) |"
    suites, per_task = [], []
    for suite in args.suites:
        t = time.time()
        res = rollout_suite(suite, args.episodes, args.num_envs, args.seed, args.chunk, SITES[args.sites])
        a_tok = envs.make(suite).action_tokens
        suites.append(summarize(suite, res, a_tok) | dict(seconds=time.time() - t))
        names = envs.list_tasks(None)
        for tid in sorted(set(res["task"])):
            sel = [i for i, x in enumerate(res["task"]) if x == tid]
            sub = {k: [v[i] for i in sel] for k, v in res.items()}
            per_task.append(summarize(names[tid], sub, a_tok))
        print(f"{suite}: {100 * suites[-1]['success']:.1f}% of {suites[-1]['episodes']} "
              f"({time.time() - t:.0f}s)", flush=True)
        # after every suite, so a run cut short keeps its results
        write_json(args.out, dict(device=device, device_kind=device_kind(), jax=jax.__version__, seed=args.seed,
                                  suites=suites, tasks=per_task, argv=sys.argv[1:] if argv is None else list(argv)))
    text = "\n".join([f"Base policy success ({device_kind()}, seed {args.seed})", "", head, "|---|---|---|---|---|",
                      *(_row(s) for s in suites), "", "Per task", "", head.replace("| suite", "| task"),
                      "|---|---|---|---|---|", *(_row(s) for s in per_task)])
    print("\n" + text)
    write_text(args.md, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
