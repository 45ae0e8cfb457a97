"""Frozen evaluation with live experience growth, the baselines, and the paper's Table 1 (Sec. 4, App. B.4).

    python eval.py --checkpoint runs/spatial-default-s0                  # the run's own suite, all methods
    python eval.py --checkpoint 'runs/efn-{suite}' --suites spatial,object,goal,long \\
        --baseline_checkpoints 'resact=runs/resact-{suite}' --out runs/eval

Every weight is frozen: the actor is deterministic (scale * tanh of the mean) and retrieval takes the argmax of
the instruction-filtered, efficiency-weighted score (``--retrieval_temperature`` > 0 samples instead). Episodes
run in waves of ``--wave_envs`` batched envs; after each wave the successful rollouts are appended to the bank
(``--admit all``: every rollout) under the per-task cap ``--vol`` with ``--retention``. Methods (rows):

    base      the frozen base policy
    knn_rag   execute the stored latent action of the nearest bank step (fallback: the base action); it grows
              the bank under the largest --vol
    resact    residual SAC without retrieval on the env reward (a ``train.py --no_retrieval`` checkpoint)
    efn       EFN, one row per --vol

Run-directory convention. A checkpoint is a ``train.py`` run directory (``config.json`` naming its suite, and
``policy/``, the exported policy with its offline bank) and covers ONE suite, or every suite when it was trained
with ``train.py --suite all`` (then a plain path evaluates all four suites). For per-suite runs put
``{suite}`` in the path: ``--checkpoint runs/efn-{suite}`` reads runs/efn-spatial, runs/efn-object, ...
Without ``--suites`` the suites are those whose directory exists (a plain path: its own suite). The ResAct
checkpoint defaults to the sibling ``<checkpoint's parent>/resact-{suite}`` (train it with
``train.py --no_retrieval --suite S --run_dir runs/resact-S``); override with ``--baseline_checkpoints
resact=PATH`` ({suite} allowed). A missing or unusable baseline checkpoint skips that row with a one-line
reason; a missing or mismatched main checkpoint is an error (exit 2). To let the bank fill towards Vol before
anything is scored, add ``--warmup_waves N`` (growth-only waves on their own key stream). ``--jobs N`` evaluates
up to N suites at once in worker processes (each suite's rollout program compiles on its own; the table is the
same as one process gives). Output (default ``<checkpoint>/eval``,
or ``<parent>/<name with {suite} -> all>/eval`` for a template): results.md, results.json, plots/*.png.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time

import train  # its module level is stdlib only: JAX loads inside the functions that need it

SUITES = ("spatial", "object", "goal", "long")
METHOD_ORDER = ("base", "knn_rag", "resact", "efn")
LABELS = {"base": "Base", "knn_rag": "+kNN-RAG", "resact": "+ResAct"}
BASELINES = ("resact",)
AVERAGE_LEGEND = "Average: mean of the suite columns (* = not every suite; for Step, of the suites with a success)."
DEFAULT_SIMILARITY_THRESHOLD = 0.9  # efn_jax.growth.DEFAULT_SIMILARITY_THRESHOLD (kept here: no JAX import)


class UsageError(Exception):
    """A problem with the user's input or a checkpoint, reported as one line without a traceback."""


# ----------------------------------------------------------------------------------------------- arguments

def _csv(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="train.py run directory; may contain {suite} (see above)")
    p.add_argument("--suites", default=None, help="comma list of spatial,object,goal,long (default: every suite whose checkpoint exists)")
    p.add_argument("--methods", default="base,knn_rag,resact,efn", help="comma list of base,knn_rag,resact,efn (default: %(default)s)")
    p.add_argument("--vol", default="300,1000", help="per-task bank caps in rollouts, one EFN row each (default: %(default)s)")
    p.add_argument("--episodes_per_task", type=int, default=150, help="at least this many episodes per task (default: %(default)s)")
    p.add_argument("--wave_envs", type=int, default=512, help="envs per wave; the bank grows after each wave (default: %(default)s)")
    p.add_argument("--min_waves", type=int, default=1, help="run at least this many scored waves per method (default: %(default)s)")
    p.add_argument("--warmup_waves", type=int, default=0,
                   help="growth methods: unscored waves that only grow the bank before the scored ones "
                        "(own key stream; default: %(default)s)")
    p.add_argument("--admit", choices=("success", "all"), default="success",
                   help="which finished rollouts are appended during live growth (default: %(default)s)")
    p.add_argument("--retention", choices=("shortest_success", "fifo", "reservoir"), default="shortest_success",
                   help="which rollout a task at its cap replaces (default: %(default)s)")
    p.add_argument("--success_detector", choices=("env", "similarity"), default="env",
                   help="success flag for growth: the env's, or the App. C.1 final-frame similarity detector "
                        "(default: %(default)s)")
    p.add_argument("--similarity_threshold", type=float, default=None,
                   help="--success_detector similarity: Sinkhorn similarity needed (default 0.9)")
    p.add_argument("--retrieval_temperature", type=float, default=0.0,
                   help="EFN retrieval: 0 = argmax (default); > 0 samples softmax(score / T) over the top-k")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default: %(default)s)")
    p.add_argument("--out", default=None, help="output directory (default: <checkpoint>/eval)")
    p.add_argument("--baseline_checkpoints", default=None,
                   help="comma list of name=path ({suite} allowed); name: resact (default: <checkpoint's parent>/resact-{suite})")
    p.add_argument("--no_plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--physics", choices=("jax", "warp"), default="jax",
                   help="MJX backend of the env's physics step (warp needs warp-lang; default: %(default)s)")
    p.add_argument("--jobs", type=int, default=1,
                   help="evaluate up to this many suites at once, one worker process each (their compiles run in "
                        "parallel; each worker gets 0.9/jobs of the GPU memory unless XLA_PYTHON_CLIENT_MEM_FRACTION "
                        "is set; default: %(default)s)")
    p.add_argument("--part", default=None, help=argparse.SUPPRESS)  # worker of --jobs: write the suites here
    args = p.parse_args(argv)
    for name in ("episodes_per_task", "wave_envs", "min_waves", "jobs"):
        if getattr(args, name) <= 0:
            p.error(f"--{name} must be positive, got {getattr(args, name)}")
    if args.warmup_waves < 0:
        p.error(f"--warmup_waves must be >= 0, got {args.warmup_waves}")
    if args.retrieval_temperature < 0:
        p.error("--retrieval_temperature must be >= 0")
    return args


def parse_methods(text: str) -> list[str]:
    methods = _csv(text)
    bad = [m for m in methods if m not in METHOD_ORDER]
    if bad or not methods:
        raise UsageError(f"unknown method(s) {', '.join(bad) or '(none given)'}; valid: {', '.join(METHOD_ORDER)}")
    return [m for m in METHOD_ORDER if m in methods]


def parse_vols(text: str) -> list[int]:
    try:
        vols = sorted({int(v) for v in _csv(text)})
    except ValueError:
        raise UsageError(f"--vol must be a comma list of positive integers, got {text!r}") from None
    if not vols or vols[0] < 1:
        raise UsageError(f"--vol must be a comma list of positive integers, got {text!r}")
    return vols


def parse_baselines(text: str | None) -> dict[str, str]:
    out = {}
    for item in _csv(text or ""):
        name, sep, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if not sep or not path:
            raise UsageError(f"--baseline_checkpoints entries are name=path, got {item!r}")
        if name not in BASELINES:
            raise UsageError(f"unknown baseline {name!r} in --baseline_checkpoints; valid: {', '.join(BASELINES)}")
        out[name] = path
    return out


# ----------------------------------------------------------------------------------------------- checkpoints

def resolve(template: str, suite: str) -> str:
    return template.replace("{suite}", suite)


def read_run(path: str) -> dict:
    """``{"policy": dir, "suite": str|None, "tasks": str|None}`` for a run directory (or an exported policy
    directory inside one); raises UsageError when there is no exported policy."""
    if not os.path.exists(path):
        raise UsageError(f"no checkpoint at {path!r} (expected a train.py run directory with config.json and "
                         f"policy/)")
    if os.path.isfile(os.path.join(path, "policy", "config.json")):
        policy, run_config = os.path.join(path, "policy"), os.path.join(path, "config.json")
    elif os.path.isfile(os.path.join(path, "config.json")) and _is_policy(os.path.join(path, "config.json")):
        policy, run_config = path, os.path.join(os.path.dirname(os.path.abspath(path)), "config.json")
    else:
        raise UsageError(f"{path!r} holds no exported policy (no policy/config.json: the training run did not "
                         f"finish?)")
    suite = tasks = None
    if os.path.isfile(run_config):
        try:
            with open(run_config) as f:
                saved = json.load(f)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise UsageError(f"{run_config!r} is not valid JSON ({e})") from None
        if isinstance(saved, dict) and "suite" in saved:
            suite, tasks = saved.get("suite"), saved.get("tasks")
            import envs

            why = envs.version_mismatch(saved.get("env_version"))
            if why:
                raise UsageError(f"{path!r} {why} (retrain it with train.py)")
    return dict(path=path, policy=policy, suite=suite, tasks=tasks)


def _is_policy(file: str) -> bool:
    try:
        with open(file) as f:
            return json.load(f).get("format") == "efn_jax.policy"
    except (OSError, ValueError, AttributeError):
        return False


def envs_all() -> str:
    import envs

    return envs.ALL


def check_suite(run: dict, suite: str, what: str) -> str | None:
    """None when ``run`` is for ``suite``, else why not."""
    if run["suite"] in (None, envs_all()):
        return None
    if run["suite"] != suite:
        return f"{what} {run['path']!r} was trained on suite {run['suite']!r}, not {suite!r}"
    return None


def plan_suites(args) -> list[tuple[str, dict]]:
    """[(suite, main run)] after checking every main checkpoint that needs no JAX (paths, suites)."""
    template = args.checkpoint
    if args.suites:
        suites = _csv(args.suites)
        bad = [s for s in suites if s not in SUITES]
        if bad or not suites:
            raise UsageError(f"unknown suite(s) {', '.join(bad) or '(none given)'}; valid: {', '.join(SUITES)}")
        suites = [s for s in SUITES if s in suites]
    elif "{suite}" in template:
        suites = [s for s in SUITES if os.path.exists(resolve(template, s))]
        if not suites:
            raise UsageError(f"no checkpoint matches {template!r} for any suite ({', '.join(SUITES)})")
    else:
        suites = [read_run(template)["suite"]]
        if suites[0] is None:
            raise UsageError(f"cannot tell the suite of {template!r} (no run config.json); pass --suites")
        if suites[0] == envs_all():  # trained on every task: evaluated on every suite
            suites = list(SUITES)
        elif suites[0] not in SUITES:
            raise UsageError(f"checkpoint {template!r} names unknown suite {suites[0]!r}")
    plan = []
    for suite in suites:
        run = read_run(resolve(template, suite))
        why = check_suite(run, suite, "checkpoint")
        if why:
            raise UsageError(why)
        plan.append((suite, run))
    return plan


def default_out(template: str) -> str:
    if "{suite}" not in template:
        return os.path.join(template, "eval")
    parent, name = os.path.split(os.path.normpath(template))
    return os.path.join(parent, name.replace("{suite}", "all"), "eval")


def baseline_template(args, name: str) -> str:
    given = parse_baselines(args.baseline_checkpoints)
    if name in given:
        return given[name]
    parent = os.path.dirname(os.path.normpath(args.checkpoint))
    return os.path.join(parent, f"{name}-{{suite}}")


def load_main(run: dict, suite: str, methods: list[str]):
    from efn_jax.checkpoint import CheckpointError, load_policy

    try:
        loaded = load_policy(run["policy"])
    except CheckpointError as e:
        raise UsageError(str(e)) from None
    if "efn" in methods and not loaded.config.sac.use_retrieval:
        raise UsageError(f"checkpoint {run['path']!r} is a ResAct-style policy (trained with --no_retrieval); pass "
                         f"it as --baseline_checkpoints resact=... and give an EFN checkpoint")
    return loaded


def load_baseline(template: str, suite: str, name: str):
    """(loaded policy, None) or (None, one-line reason it is skipped)."""
    from efn_jax.checkpoint import CheckpointError, load_policy

    path = resolve(template, suite)
    try:
        run = read_run(path)
    except UsageError as e:
        return None, str(e)
    why = check_suite(run, suite, f"{name} checkpoint")
    if why:
        return None, why
    try:
        loaded = load_policy(run["policy"])
    except CheckpointError as e:
        return None, str(e)
    if loaded.config.sac.use_retrieval:
        return None, f"{path!r} uses retrieval: a ResAct baseline is trained with train.py --no_retrieval"
    return loaded, None


def check_shapes(config, policy, what: str) -> None:
    try:
        train.check_shapes(config, policy, what)
    except train.UsageError as e:
        raise UsageError(str(e)) from None


# ----------------------------------------------------------------------------------------------- evaluation

def method_rows(methods: list[str], vols: list[int]) -> list[tuple[str, str, str, int | None]]:
    """[(row key, method, label, vol)] in the paper's order."""
    rows = []
    for m in methods:
        if m == "efn":
            rows += [(f"efn_vol{v}", "efn", f"+EFN (Vol={v})", v) for v in vols]
        else:
            rows.append((m, m, LABELS[m], max(vols) if m == "knn_rag" else None))
    return rows


def summarize_run(run, task_ids, task_names) -> dict:
    from efn_jax.metrics import summarize

    per_task = {}
    for t in task_ids:
        m = run.task_id == t
        per_task[task_names[t]] = summarize(run.success[m], run.steps[m], run.finished[m])
    return dict(summary=summarize(run.success, run.steps, run.finished), per_task=per_task)


def evaluate_suite(suite: str, run_info: dict, args, methods, vols, out_dir: str, log) -> dict:
    import jax
    from tqdm import tqdm

    import envs
    from efn_jax import bank as bank_lib
    from efn_jax import growth

    main = load_main(run_info, suite, methods)
    try:
        env, policy, _, horizon = train.make_env(suite, run_info["tasks"], args.wave_envs, args.physics)
    except train.UsageError as e:
        raise UsageError(str(e)) from None
    check_shapes(main.config, policy, f"checkpoint {run_info['path']!r}")
    names = envs.list_tasks(suite) if not run_info["tasks"] else [f"{suite}/{run_info['tasks']}"]
    task_names = {i: envs.tasks.full_name(t) for i, t in enumerate(envs.tasks.TASKS)}
    task_ids = [i for i, n in task_names.items() if n in names]
    skipped = {}
    resact = None
    if "resact" in methods:
        resact, why = load_baseline(baseline_template(args, "resact"), suite, "resact")
        if resact is not None:
            try:
                check_shapes(resact.config, policy, "the resact checkpoint")
            except UsageError as e:
                resact, why = None, str(e)
        if resact is None:
            skipped["resact"] = why
            log(f"{suite}: resact skipped: {why}")
    threshold = args.similarity_threshold if args.similarity_threshold is not None else DEFAULT_SIMILARITY_THRESHOLD
    start = growth.starting_bank(main.bank, max_vol=max(vols), num_suite_tasks=len(task_ids), slot_len=horizon,
                                 retention=args.retention, seed=args.seed)
    evaluator = growth.Evaluator(env, policy, main.config, main.params, args.wave_envs, horizon,
                                 resact_config=resact.config if resact else None,
                                 resact_params=resact.params if resact else None,
                                 retrieval_temperature=args.retrieval_temperature or None)
    rows = method_rows(methods, vols)
    plot_key = next((k for k, m, _, v in reversed(rows) if m == "efn"), None) or \
        next((k for k, m, _, _ in rows if m == "knn_rag"), None)
    rng = jax.random.fold_in(jax.random.key(args.seed), SUITES.index(suite))
    planned = growth.planned_waves(args.episodes_per_task, len(task_ids), args.wave_envs, args.min_waves)
    active = [r for r in rows if r[1] not in skipped]
    warm = args.warmup_waves * sum(r[1] in growth.GROWS for r in active)
    bar = tqdm(total=planned * len(active) + warm, unit="wave", dynamic_ncols=True, desc=suite, file=sys.stderr)
    results, runs = {}, {}
    offline = dict(rollouts=int(bank_lib.num_rollouts(start)), steps=int(bank_lib.num_rows(start)),
                   per_task={task_names[t]: int(c) for t, c in zip(task_ids, growth.suite_counts(start, task_ids))})
    for key, method, label, vol in rows:
        if method in skipped:
            results[key] = dict(label=label, method=method, vol=vol, skipped=skipped[method])
            continue
        bar.set_description(f"{suite} {label}")

        def on_wave(point, bar=bar):
            if bar.n >= bar.total:
                bar.total += 1
            bar.update(1)
            bar.set_postfix(success=f"{point['success']:.0f}%", stored=point["stored_rollouts"])

        run = evaluator.run(method, start, rng, task_ids=task_ids, episodes_per_task=args.episodes_per_task,
                            vol=vol, admit=args.admit, detector=args.success_detector, threshold=threshold,
                            min_waves=args.min_waves, warmup_waves=args.warmup_waves,
                            keep_first_wave=(key == plot_key), on_wave=on_wave)
        runs[key] = run
        entry = dict(label=label, method=method, vol=vol, waves=run.waves, wall_s=round(run.wall_s, 2),
                     curve=run.curve, **summarize_run(run, task_ids, task_names))
        if run.bank is not None:
            entry["final_bank"] = dict(rollouts=int(bank_lib.num_rollouts(run.bank)),
                                       per_task={task_names[t]: int(c) for t, c in
                                                 zip(task_ids, growth.suite_counts(run.bank, task_ids))})
        results[key] = entry
    bar.close()
    plots = {}
    if not args.no_plots:
        plots = make_plots(suite, rows, results, runs, plot_key, main.config, policy, out_dir, args.seed)
    return dict(checkpoint=run_info["path"], tasks=[task_names[t] for t in task_ids], horizon=horizon,
                offline_bank=offline, waves_planned=planned, methods=results, rows=[r[0] for r in rows],
                plots=plots)


def make_plots(suite, rows, results, runs, plot_key, config, policy, out_dir, seed) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from efn_jax import growth, plots

    plot_dir = os.path.join(out_dir, "plots")
    made = {}
    curves = {results[k]["label"]: results[k]["curve"] for k, m, _, _ in rows if k in runs and m in growth.GROWS}
    flat = {results[k]["label"]: results[k]["summary"]["success"] for k, m, _, _ in rows
            if k in runs and m not in growth.GROWS}
    if curves or flat:
        made["growth"] = plots.plot_growth(curves, os.path.join(plot_dir, f"{suite}_growth.png"),
                                           f"{suite}: success vs stored rollouts (live growth)", flat)
    if plot_key is None or plot_key not in runs or runs[plot_key].first_wave is None:
        return {k: os.path.relpath(v, out_dir) for k, v in made.items()}
    eps, bank = runs[plot_key].first_wave, runs[plot_key].first_bank
    label = results[plot_key]["label"]
    success, steps = np.asarray(eps.success), np.asarray(eps.steps)
    info = jax.tree.map(np.asarray, eps.info)
    candidates = np.flatnonzero(success & (steps >= 2))
    e = int(candidates[0]) if len(candidates) else int(np.argmax(steps))
    n = int(steps[e])
    if n >= 2:
        terms = growth.reward_along_rollout(bank, eps.tokens[e, :n], jnp.asarray(info.row[:n, e]),
                                            jnp.asarray(info.successor[:n, e]), reward_config=config.reward)
        terms = {k: np.where(info.valid[:n - 1, e], np.asarray(v), np.nan) for k, v in terms.items()}
        made["reward"] = plots.plot_reward_decomposition(
            terms, os.path.join(plot_dir, f"{suite}_reward.png"),
            f"{suite} {label}: Eq. 13 terms along one {'successful ' if success[e] else ''}rollout")
        frame = eps.tokens[e, n // 2]
        found = growth.topk_example(bank, frame, policy.instruction(int(np.asarray(eps.task_id)[e])),
                                    jax.random.fold_in(jax.random.key(seed), 7), config.retrieval)
        made["topk"] = plots.plot_topk(np.asarray(found.topk_scores), np.asarray(found.topk_probs),
                                       os.path.join(plot_dir, f"{suite}_topk.png"),
                                       f"{suite}: top-{config.retrieval.k} scores vs sampling probability (τ="
                                       f"{config.retrieval.temperature})")
    if results[plot_key]["method"] == "efn":
        t_idx, e_idx = np.nonzero(np.arange(info.executed.shape[0])[:, None] < steps[None, :])
        pick = np.linspace(0, len(t_idx) - 1, min(400, len(t_idx))).astype(int)
        base = np.asarray(eps.base_actions)[e_idx[pick], t_idx[pick]].reshape(len(pick), -1)
        corrected = info.executed[t_idx[pick], e_idx[pick]].reshape(len(pick), -1)
        made["residual_pca"] = plots.plot_residual_pca(base, corrected,
                                                       os.path.join(plot_dir, f"{suite}_residual_pca.png"),
                                                       f"{suite} {label}: base vs corrected latent actions")
    return {k: os.path.relpath(v, out_dir) for k, v in made.items()}


# ----------------------------------------------------------------------------------------------- the table

def average(suites: dict, key: str) -> dict | None:
    """Mean over the suites of each suite's success % and success-conditioned steps (the paper's Average)."""
    vals = [s["methods"][key]["summary"] for s in suites.values()
            if key in s["methods"] and "summary" in s["methods"][key]]
    if not vals:
        return None
    steps = [v["steps"] for v in vals if v["steps"] == v["steps"]]  # a suite without a success has no steps
    return dict(success=sum(v["success"] for v in vals) / len(vals),
                steps=sum(steps) / len(steps) if steps else float("nan"), suites=len(vals),
                complete=len(vals) == len(suites), steps_complete=len(steps) == len(suites))


def table(results: dict) -> dict:
    """{"columns": [suite names..., "Average"], "rows": [[label, succ, step, succ, step, ...]]}: the cells of
    Table 1 as strings (deterministic for a given seed)."""
    suites = results["suites"]
    keys = []
    for s in suites.values():
        keys += [k for k in s["rows"] if k not in keys]
    rows = []
    for key in keys:
        label = next(s["methods"][key]["label"] for s in suites.values() if key in s["methods"])
        cells = [label]
        for s in suites.values():
            entry = s["methods"].get(key)
            if entry is None or "summary" not in entry:
                cells += ["skipped" if entry else "—", "—"]
                continue
            m = entry["summary"]
            cells += [f"{m['success']:.1f} [{m['ci_low']:.1f}, {m['ci_high']:.1f}]", _steps(m["steps"])]
        avg = results["average"].get(key)
        if avg is None:
            cells += ["—", "—"]
        else:
            mark = "" if avg["complete"] else "*"
            step_mark = "" if avg["steps_complete"] or avg["steps"] != avg["steps"] else "*"
            cells += [f"{avg['success']:.1f}{mark}", _steps(avg["steps"]) + step_mark]
        rows.append(cells)
    return dict(columns=[s.capitalize() for s in suites] + ["Average"], rows=rows)


def _steps(x: float) -> str:
    return "—" if x != x else f"{x:.1f}"


def format_console(tab: dict) -> str:
    header = ["Method"] + [h for c in tab["columns"] for h in (f"{c} Succ.↑", "Step↓")]
    rows = [header] + tab["rows"]
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    groups = ["".ljust(widths[0])]
    for j, c in enumerate(tab["columns"]):
        w = widths[1 + 2 * j] + 2 + widths[2 + 2 * j]
        groups.append(c.center(w))
    sub = ["Method".ljust(widths[0])]
    for j in range(len(tab["columns"])):
        sub.append("Succ.↑".rjust(widths[1 + 2 * j]) + "  " + "Step↓".rjust(widths[2 + 2 * j]))
    lines = [" | ".join(groups), " | ".join(sub), "-+-".join("-" * len(g) for g in groups)]
    for r in tab["rows"]:
        cells = [r[0].ljust(widths[0])]
        for j in range(len(tab["columns"])):
            cells.append(r[1 + 2 * j].rjust(widths[1 + 2 * j]) + "  " + r[2 + 2 * j].rjust(widths[2 + 2 * j]))
        lines.append(" | ".join(cells))
    return "\n".join(lines)


def format_markdown(tab: dict) -> str:
    header = ["Method"] + [h for c in tab["columns"] for h in (f"{c} Succ. ↑", f"{c} Step ↓")]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in tab["rows"]]
    return "\n".join(lines)


def results_markdown(results: dict, tab: dict) -> str:
    s = results["settings"]
    out = [f"# Evaluation: {', '.join(results['suites'])}", "",
           f"`{results['command']}`", "",
           f"Device: {results['device']}; seed {s['seed']}; at least {s['episodes_per_task']} episodes per task in "
           f"waves of {s['wave_envs']} envs ({s['warmup_waves']} unscored warm-up waves of growth first); growth admits {s['admit']} rollouts ({s['success_detector']} success "
           f"flag), retention {s['retention']}, Vol {s['vol']} rollouts per task; retrieval "
           f"{'argmax' if not s['retrieval_temperature'] else 'sampled at T=%g' % s['retrieval_temperature']}.",
           "", "Succ.: success % [95% Wilson interval]; Step: mean decision steps of the successful episodes. "
           + AVERAGE_LEGEND, "", format_markdown(tab), ""]
    for suite, r in results["suites"].items():
        skipped = [(v["label"], v["skipped"]) for v in r["methods"].values() if "skipped" in v]
        out += [f"## {suite}", "", f"Checkpoint `{r['checkpoint']}`; offline bank {r['offline_bank']['rollouts']} "
                f"rollouts ({r['offline_bank']['steps']} steps).", ""]
        for label, why in skipped:
            out.append(f"- {label} skipped: {why}")
        if skipped:
            out.append("")
        labels = [v["label"] for v in r["methods"].values() if "summary" in v]
        out += ["| Task | " + " | ".join(labels) + " |", "|:---|" + "---:|" * len(labels)]
        for task in r["tasks"]:
            cells = []
            for v in r["methods"].values():
                if "summary" in v:
                    m = v["per_task"][task]
                    cells.append(f"{m['success']:.1f} ({m['episodes']} ep., {_steps(m['steps'])} st.)")
            out.append(f"| {task} | " + " | ".join(cells) + " |")
        out.append("")
        for name, path in r.get("plots", {}).items():
            out.append(f"![{suite} {name}]({path})")
        out.append("")
    return "\n".join(out)


# ----------------------------------------------------------------------------------------------- main

def run(args) -> int:
    methods = parse_methods(args.methods)
    vols = parse_vols(args.vol)
    parse_baselines(args.baseline_checkpoints)
    plan = plan_suites(args)
    out_dir = args.out or default_out(args.checkpoint)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise UsageError(f"output directory {out_dir!r} cannot be created: {e.strerror}") from None
    t0 = time.time()
    if args.jobs > 1 and len(plan) > 1:
        suites, device_name = run_workers(args, [suite for suite, _ in plan], out_dir)
    else:
        suites, device_name = evaluate_suites(args, plan, methods, vols, out_dir)
    if args.part:
        with open(args.part, "w") as f:
            json.dump(dict(device=device_name, suites=suites), f, default=lambda x: x.tolist())  # NaN kept
        return 0
    keys = []
    for s in suites.values():
        keys += [k for k in s["rows"] if k not in keys]
    results = dict(command=train.command_line("eval.py", args.argv), device=device_name,
                   settings=dict(seed=args.seed, episodes_per_task=args.episodes_per_task, wave_envs=args.wave_envs,
                                 min_waves=args.min_waves, warmup_waves=args.warmup_waves, admit=args.admit,
                                 retention=args.retention,
                                 success_detector=args.success_detector,
                                 similarity_threshold=(args.similarity_threshold if args.similarity_threshold is not None
                                                       else DEFAULT_SIMILARITY_THRESHOLD)
                                 if args.success_detector == "similarity" else None, vol=vols, methods=methods,
                                 retrieval_temperature=args.retrieval_temperature),
                   suites=suites, average={k: average(suites, k) for k in keys})
    tab = table(results)
    results["table"] = tab
    results["wall_s"] = round(time.time() - t0, 1)
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(_jsonable(results), f, indent=1)
        f.write("\n")
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(results_markdown(results, tab))
    print(format_console(tab))
    print(f"wrote {os.path.join(out_dir, 'results.md')}, results.json and {sum(len(s['plots']) for s in suites.values())}"
          f" plots in {results['wall_s']:.0f}s")
    return 0


def evaluate_suites(args, plan, methods, vols, out_dir: str) -> tuple[dict, str]:
    """({suite: results}, device name), one suite after the other in this process."""
    import warnings

    warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
    import jax

    device_name = train.device_name(jax.devices()[0])
    log = lambda msg: print(msg, file=sys.stderr)
    suites = {}
    for suite, run_info in plan:
        t_suite = time.time()
        suites[suite] = evaluate_suite(suite, run_info, args, methods, vols, out_dir, log)
        suites[suite]["wall_s"] = round(time.time() - t_suite, 1)
    return suites, device_name


def worker_argv(args, suite: str, out_dir: str, part: str) -> list[str]:
    """The command line of the --jobs worker for ``suite``: this run's arguments with the suite, the output
    directory (shared: plot names carry the suite) and the part file appended (argparse keeps the last)."""
    return [*args.argv, "--suites", suite, "--out", out_dir, "--jobs", "1", "--part", part]


def run_workers(args, suites: list[str], out_dir: str) -> tuple[dict, str]:
    """Evaluates the suites in up to ``args.jobs`` worker processes; ({suite: results} in suite order, device).
    This process never touches the accelerator (the workers need its memory)."""
    import subprocess
    import tempfile

    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / min(args.jobs, len(suites)):.3f}")
    parts_dir = tempfile.mkdtemp(prefix="parts-", dir=out_dir)
    parts = {s: os.path.join(parts_dir, f"{s}.json") for s in suites}
    pending, running, failed = list(suites), {}, []
    try:
        while pending or running:
            while pending and len(running) < args.jobs:
                s = pending.pop(0)
                cmd = [sys.executable, os.path.abspath(__file__), *worker_argv(args, s, out_dir, parts[s])]
                running[s] = subprocess.Popen(cmd, env=env)
            time.sleep(0.5)
            for s, proc in list(running.items()):
                if proc.poll() is not None:
                    del running[s]
                    if proc.returncode != 0:
                        oom = ", killed: out of memory?" if proc.returncode == -9 else ""
                        failed.append(f"{s} (status {proc.returncode}{oom})")
        if failed:
            raise UsageError(f"--jobs: the worker of suite(s) {', '.join(failed)} failed; see its messages above")
        results, device = {}, ""
        for s in suites:
            with open(parts[s]) as f:
                part = json.load(f)
            results[s], device = part["suites"][s], part["device"]
        return results, device
    finally:
        for proc in running.values():  # interrupted: stop the workers still running
            proc.terminate()
        shutil.rmtree(parts_dir, ignore_errors=True)


def _jsonable(x):
    """NaN -> None (strict JSON), NumPy scalars -> Python."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main(argv=None) -> int:
    args = parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return run(args)
    except UsageError as e:
        print(f"eval.py: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
