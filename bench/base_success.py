"""Success of the frozen base policy on every suite (deterministic seeds, one episode per env).

    python bench/base_success.py --episodes 1024 --num_envs 1024 --out bench/results/base_success.json
    python bench/base_success.py --quick --out /tmp/base_success.json     # CPU check of the script
    python bench/base_success.py --sites train --out bench/results/base_success_sites.json   # at the sites
    python bench/base_success.py --base bc --seed 1000 --out bench/results/bc_base/base_success.json  # BC base
    python bench/base_success.py --workers 2 ...      # two suites at a time, each in its own process (CPU)

Prints a Markdown table (suite, episodes, success % with its 95% Wilson interval, success-
conditioned mean decision steps and control steps) and the per-task breakdown, plus the JAX
device; writes the same numbers as JSON to --out and the tables to --md.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

import envs
from envs import rollout
from _util import add_cache_argument, device_kind, device_name, use_compilation_cache, write_json, write_text
from efn_jax.metrics import wilson_interval


SITES = {"none": None, "train": envs.TRAIN_SITES, "heldout": envs.HELD_OUT_SITES}


def rollout_suite(suite: str, episodes: int, num_envs: int, seed: int, chunk: int, sites=None,
                  base: str = "scripted") -> dict:
    """Per-episode outcomes of ``episodes`` episodes (envs.rollout.base_outcomes); ``sites``: the deployment-site
    range (first, count) the episodes draw from, or None for the fixed scene; ``base``: the base policy."""
    env = envs.make(suite, base=base, **({} if sites is None else dict(sites=sites)))
    return rollout.base_outcomes(env, episodes, num_envs, seed, chunk)


def timed_rollout_suite(*args) -> tuple[dict, float]:
    """(``rollout_suite(*args)``, its seconds)."""
    t = time.time()
    return rollout_suite(*args), time.time() - t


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


def suite_rows(suite: str, res: dict, seconds: float) -> tuple[dict, list]:
    """(``summarize`` of the suite's episodes with their seconds, ``summarize`` of each task's)."""
    a_tok = envs.make(suite).action_tokens
    names = envs.list_tasks(None)
    per_task = []
    for tid in sorted(set(res["task"])):
        sel = [i for i, x in enumerate(res["task"]) if x == tid]
        per_task.append(summarize(names[tid], {k: [v[i] for i in sel] for k, v in res.items()}, a_tok))
    return summarize(suite, res, a_tok) | dict(seconds=seconds), per_task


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
    parser.add_argument("--base", choices=envs.BASES, default="scripted", help="the frozen base policy")
    parser.add_argument("--workers", type=int, default=1, help="suites rolled out side by side, each in its own "
                        "process (envs.rollout.in_processes; CPU: up to one per core)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU check of the script")
    parser.add_argument("--out", default=None, help="JSON output path")
    parser.add_argument("--md", default=None, help="Markdown tables path")
    add_cache_argument(parser)
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be positive, got {args.workers}")
    q = args.quick
    args.suites = args.suites or (["spatial"] if q else list(envs.list_suites()))
    args.episodes = args.episodes or (4 if q else 1024)
    args.num_envs = args.num_envs or (4 if q else 1024)
    use_compilation_cache(args.cache_dir)

    device, t0 = device_name(), time.time()
    print(f"device: {device}", flush=True)
    head = "| suite | episodes | success % [95% CI] | mean decision steps (success) | mean control steps (success) |"
    jobs = {suite: (suite, args.episodes, args.num_envs, args.seed, args.chunk, SITES[args.sites], args.base)
            for suite in args.suites}
    # side by side: every suite at once in processes, the longest episodes first; else one after the other, the
    # results written after each, so a run cut short keeps them
    if args.workers > 1:
        batches = [sorted(args.suites, key=envs.tasks.suite_horizon, reverse=True)]
    else:
        batches = [[suite] for suite in args.suites]
    rows = {}  # suite: (its row, its tasks' rows)
    for batch in batches:
        for suite, (res, seconds) in zip(batch, rollout.in_processes(timed_rollout_suite, [jobs[s] for s in batch],
                                                                      args.workers)):
            rows[suite] = suite_rows(suite, res, seconds)
            print(f"{suite}: {100 * rows[suite][0]['success']:.1f}% of {rows[suite][0]['episodes']} ({seconds:.0f}s)",
                  flush=True)
        suites = [rows[s][0] for s in args.suites if s in rows]
        per_task = [row for s in args.suites if s in rows for row in rows[s][1]]
        write_json(args.out, dict(device=device, device_kind=device_kind(), jax=jax.__version__, seed=args.seed,
                                  base=args.base, workers=args.workers, seconds=time.time() - t0, suites=suites,
                                  tasks=per_task, argv=sys.argv[1:] if argv is None else list(argv)))
    text = "\n".join([f"Base policy ({args.base}) success ({device_kind()}, seed {args.seed})", "", head, "|---|---|---|---|---|",
                      *(_row(s) for s in suites), "", "Per task", "", head.replace("| suite", "| task"),
                      "|---|---|---|---|---|", *(_row(s) for s in per_task)])
    print("\n" + text)
    write_text(args.md, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
