"""The site learner on the real MJX path at a size a CPU runs in minutes: train at the training sites, then read the
frozen policy's dependence on its bank at held-out sites.

    python bench/site_learning.py --label teacher --out bench/results/site_learning/teacher_cpu.json
    python bench/site_learning.py --label no_teacher --set sac.teacher_weight=0 --out ...

Training: the ``sites_cpu`` preset (``sites`` at CPU sizes) on one task of object (``--task``) at the 64 training
sites for ``--epochs`` epochs (the preset's training bank of site demonstrations, or 0 to ``--site_demos`` per
task and site), any ``--set`` on top. Written per epoch: training success, residual norm, |tanh(mean)| (the
squashed mean's share of the range), log std, Q, critic loss, alpha, the teacher's loss. The base policy's success
at the training sites on its own episodes (the reference the learner must hold) and, for the trained policy
frozen, at held-out sites with
``--eval_demos`` demonstrations per task and site: the dependence table (``efn_jax.dependence``: real, permuted,
other site, current frame, empty = residual off), each row on the same episodes, evaluation seed ``--seed``
(>= 1000, fixed before the run).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import jax
import numpy as np

import envs
from envs import rollout
from _util import device_name, git_commit
from efn_jax import config as config_lib
from efn_jax import dependence, experiment, runs
from efn_jax.evaluation import EvalSettings
from efn_jax.metrics import intervals_disjoint, pooled_success, summarize

EPOCH_FIELDS = ("epoch", "env_steps", "grad_steps", "episodes", "success_rate", "residual_norm", "residual_applied",
                "residual_bound",
                "mean_abs", "log_std", "mean_q", "critic_loss", "alpha", "entropy", "teacher_loss", "reward_train",
                "retrieval_valid", "sps")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--label", required=True, help="the row's name")
    p.add_argument("--out", required=True, help="JSON file to write (a .md beside it)")
    p.add_argument("--suite", default="object")
    p.add_argument("--task", default="red_cube_to_tray")
    p.add_argument("--site_demos", type=int, default=None,
                   help="training sites hold 0 to N demonstrations per task (default: the preset's levels)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--train_seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--seed", type=int, default=1000, help="evaluation seed (>= 1000 for reported numbers)")
    p.add_argument("--eval_demos", type=int, default=8, help="demonstrations per task and held-out site")
    p.add_argument("--episodes", type=int, default=256, help="evaluation episodes per row")
    p.add_argument("--base_episodes", type=int, default=512, help="base-policy episodes at the training sites")
    p.add_argument("--wave_envs", type=int, default=256)
    p.add_argument("--skip_dependence", action="store_true")
    p.add_argument("--work_dir", default="/tmp/site_learning", help="run directory and banks")
    p.add_argument("--from_run", default=None, help="tabulate this finished run (any commit's train.py) instead of "
                   "training one; with --skip_dependence when its checkpoint predates this commit")
    p.add_argument("--quick", action="store_true", help="one short epoch of 4 envs and 4-episode rows: a check")
    args = p.parse_args(argv)
    if args.quick:
        args.epochs, args.site_demos, args.eval_demos = 1, 1, 1
        args.episodes, args.base_episodes, args.wave_envs = 4, 4, 4
        args.set = ["train.num_envs=4", "train.steps_per_epoch=10", "sac.batch_size=16", "sac.updates_per_step=1",
                    "sac.actor_warmup=8", "sac.replay_capacity=256", *args.set]
    return args


def reduced_config(args) -> config_lib.EFNConfig:
    """The ``sites_cpu`` preset with this run's demonstrations, epochs, seed and ``--set`` values."""
    config = config_lib.get_preset("sites_cpu")
    if args.site_demos is not None:
        config = config.replace(bank=dict(demo_levels=config_lib.demo_levels(args.site_demos)))
    config = config_lib.override(config, [f"train.seed={args.train_seed}"] + args.set)
    t = config.train
    return config.replace(train=dict(total_steps=t.num_envs * t.steps_per_epoch * args.epochs))


def base_at_training_sites(args) -> dict:
    """The base policy's success at the training sites, its first episode in each of ``--base_episodes`` envs
    (kept in ``--work_dir``: every row of one task, episode count and seed shares it)."""
    path = os.path.join(args.work_dir, f"base-{args.suite}-{args.task}-n{args.base_episodes}-s{args.seed}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    env = envs.make(f"{args.suite}/{args.task}", sites=envs.TRAIN_SITES)
    out = rollout.base_outcomes(env, args.base_episodes, args.wave_envs, args.seed)
    ok = np.asarray(out["success"], bool)
    result = summarize(ok, np.asarray(out["steps"]), np.ones(len(ok), bool))
    os.makedirs(args.work_dir, exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f)
    return result


def holds_the_base(epochs: list, base: dict, margin: float = 5.0, mean_fraction: float = 0.5) -> dict:
    """The criterion of ``tests/test_site_learner.py``: the second half's training success, its 95% upper bound,
    no more than ``margin`` points below the base's at the training sites, and |tanh(mean)| never past
    ``mean_fraction`` (a run that does not log it is judged on success alone)."""
    late = pooled_success(epochs, len(epochs) - len(epochs) // 2)
    means = [r["mean_abs"] for r in epochs if "mean_abs" in r]
    success_ok = late["ci_high"] >= base["success"] - margin
    mean_ok = max(means) <= mean_fraction if means else None
    return dict(second_half=late, success_ok=bool(success_ok), mean_ok=mean_ok,
                passed=bool(success_ok and mean_ok is not False))


def markdown(result: dict) -> str:
    lines = [f"# Site learner on CPU: {result['label']}", "", f"`{result['command']}`", "",
             f"{result['device']}, commit {result['commit']}, {result['date']}; config overrides: "
             f"{', '.join(result['overrides']) or 'none'}"
             + (f"; tabulated from the run {result['from_run']}" if result.get("from_run") else ""), "",
             "| epoch | episodes | success | residual norm | applied | mean |tanh| | log std | Q | critic loss | "
             "alpha | teacher |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in result["epochs"]:
        cell = lambda k, f="{:.3g}": f.format(r[k]) if k in r else "-"
        lines.append(f"| {r['epoch']} | {int(r['episodes'])} | {r['success_rate']:.3f} | {cell('residual_norm')} | "
                     f"{cell('residual_applied', '{:.2f}')} | {cell('mean_abs')} | {cell('log_std')} | "
                     f"{cell('mean_q')} | {cell('critic_loss')} | {cell('alpha')} | {cell('teacher_loss')} |")
    b, t = result["base_training_sites"], result["training_success"]
    lines += ["", f"Base at the training sites: {b['success']:.1f} [{b['ci_low']:.1f}, {b['ci_high']:.1f}] "
              f"({b['episodes']} episodes); training success over the last {t['epochs']} epochs: {t['success']:.1f} "
              f"[{t['ci_low']:.1f}, {t['ci_high']:.1f}] ({t['episodes']} episodes)."]
    c = result["criterion"]
    lines += ["", f"tests/test_site_learner.py's criterion: {'passes' if c['passed'] else 'fails'} (second half "
              f"{c['second_half']['success']:.1f}, upper bound {c['second_half']['ci_high']:.1f}, against the base "
              f"less 5 points {b['success'] - 5:.1f}; mean within half the range: {c['mean_ok']})"]
    dep = result.get("dependence")
    if dep:
        lines += ["", f"Frozen at the held-out sites {dep['sites']}, {dep['eval_demos']} demonstrations per task and "
                  f"site, evaluation seed {dep['seed']}:", "", "| variant | success % [95% CI] | episodes |",
                  "|:---|---:|---:|"]
        for name, v in dep["variants"].items():
            s = v["summary"]
            lines.append(f"| {name} | {s['success']:.1f} [{s['ci_low']:.1f}, {s['ci_high']:.1f}] | {s['episodes']} |")
        lines += ["", "real's 95% interval wholly above: "
                  + (", ".join(k for k, v in dep["real_disjoint"].items() if v) or "none")]
    return "\n".join(lines) + "\n"


def train_row(args, config, spec) -> str:
    """Train this row afresh in ``--work_dir``/``--label`` (the bank of its levels cached beside it)."""
    run_dir = os.path.join(args.work_dir, args.label)
    shutil.rmtree(run_dir, ignore_errors=True)
    levels = "-".join(str(v) for v in config.bank.demo_levels)
    bank_dir = os.path.join(args.work_dir, f"bank-{args.suite}-{args.task}-levels{levels}-s{args.train_seed}")
    train = experiment.train(config, spec, run_dir, bank_dir=bank_dir, command="bench/site_learning.py")
    if train.status != "done":
        raise SystemExit(f"training stopped: {train.status} {train.message}")
    return run_dir


def main(argv=None) -> int:
    args = parse_args(argv)
    t0 = time.time()
    config = reduced_config(args)
    spec = envs.spec(args.suite, args.task, sites=envs.TRAIN_SITES)
    run_dir = args.from_run or train_row(args, config, spec)
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        epochs = [{k: m[k] for k in EPOCH_FIELDS if k in m} for m in map(json.loads, f)]
    result = dict(label=args.label, command="python bench/site_learning.py " + " ".join(argv or sys.argv[1:]),
                  device=device_name(), commit=git_commit(), date=time.strftime("%Y-%m-%d"),
                  overrides=list(args.set), from_run=args.from_run, epochs=epochs,
                  training_success=pooled_success(epochs, max(1, len(epochs) // 2)),
                  base_training_sites=base_at_training_sites(args))
    result["criterion"] = holds_the_base(epochs, result["base_training_sites"])
    if not args.skip_dependence:
        held = envs.spec(args.suite, args.task, sites=envs.HELD_OUT_SITES)
        settings = EvalSettings(methods=("efn",), episodes_per_task=args.episodes, wave_envs=args.wave_envs,
                                seed=args.seed, site_demos=args.eval_demos, plots=False)
        table = dependence.evaluate_suite(held, runs.read_run(run_dir), settings)
        result["dependence"] = dict(sites=list(envs.HELD_OUT_SITES), eval_demos=args.eval_demos, seed=args.seed,
                                    variants={k: dict(summary=v["summary"], retrieval=v.get("retrieval"))
                                              for k, v in table["variants"].items()},
                                    real_beats=table["real_beats"],
                                    real_disjoint={k: intervals_disjoint(table["variants"]["real"]["summary"],
                                                                         v["summary"])
                                                   for k, v in table["variants"].items() if k != "real"})
    result["wall_s"] = round(time.time() - t0, 1)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.splitext(args.out)[0] + ".md", "w") as f:
        f.write(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
