"""Does the frozen EFN read its retrieved experience? One trained policy scored on the same reset keys with its
bank replaced by variants that keep the bank's shapes but break what retrieval returns, and with the retrieved
context replaced by the current frame. No variant grows its bank. If the policy scores the same with its real
bank as with a shuffled one or another task's, its residual ignores retrieval: it learned its correction from the
current frame alone.

Variants (``VARIANTS``):
    real           the run's offline bank
    permuted       the stored rows' tokens and latent actions shuffled across steps and rollouts, their keys kept:
                   retrieval picks the rows it picks with the real bank, but what it hands the actor is some other
                   step of some other rollout
    other_task     every stored rollout relabelled as the next task of the suite (instruction embedding and task
                   id), so the instruction filter hands each task another task's experience
    other_site     (a bank of several deployment sites) every stored rollout relabelled as the next site's, so
                   each episode retrieves another site's experience of its task
    empty          no row at all: every decision falls back to the base action (the residual is off: this row is
                   the base policy, not evidence that the policy reads its bank)
    current_frame  the real bank, but the actor's retrieved context is the current frame and base action
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax.evaluation import report
from efn_jax.evaluation.evaluator import CURRENT_FRAME, MAIN, Evaluator, retrieval_quality
from efn_jax.evaluation.pipeline import EvalSettings, eval_bank
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.bank import ExperienceBank
from efn_jax.metrics import gap_outside_intervals
from efn_jax.running import runs

VARIANTS = ("real", "permuted", "other_task", "other_site", "empty", "current_frame")
STREAM = 3_000_017  # the variants' waves draw from their own key stream (the same for every variant)


def row_tasks(bank: ExperienceBank) -> np.ndarray:
    """[N] the task of each row's rollout (host)."""
    return np.repeat(np.asarray(bank.rollout_task), bank.slot_len)


def permutation(bank: ExperienceBank, rng) -> tuple[np.ndarray, np.ndarray]:
    """(stored rows, the row each takes its content from): one random permutation of the stored rows."""
    rows = np.flatnonzero(np.asarray(bank.valid))
    return rows, rows[np.asarray(jax.random.permutation(rng, len(rows)))]


def permuted(bank: ExperienceBank, rng) -> ExperienceBank:
    """The stored rows' tokens and latent actions (base and executed) shuffled among the stored rows (one random
    permutation), their keys left in place, so retrieval's choice is unchanged and its content is another step's."""
    rows, source = permutation(bank, rng)
    move = lambda x: x.at[rows].set(x[source])
    return bank.replace(tokens=move(bank.tokens), actions=move(bank.actions), executed=move(bank.executed))


def stored_sites(bank: ExperienceBank) -> np.ndarray:
    """The distinct deployment sites of the stored rollouts, ascending."""
    return np.unique(np.asarray(bank.rollout_site)[np.asarray(bank.rollout_valid)])


def other_site(bank: ExperienceBank) -> ExperienceBank:
    """Every stored rollout's site relabelled as the next stored site (cyclically): each site's episodes then
    retrieve another site's experience."""
    sites = stored_sites(bank)
    if len(sites) < 2:
        raise ValueError("other_site needs a bank of at least two sites")
    site = np.asarray(bank.rollout_site)
    stored = np.asarray(bank.rollout_valid)
    relabel = np.where(stored, sites[(np.searchsorted(sites, site) + 1) % len(sites)], site)
    return bank.replace(rollout_site=jnp.asarray(relabel, jnp.int32))


def other_task(bank: ExperienceBank, task_ids, instruction) -> ExperienceBank:
    """Every stored rollout of ``task_ids[i]`` relabelled as ``task_ids[i + 1]`` (cyclically): its task id and its
    instruction embedding (``instruction(task_id)``, the base policy's)."""
    task_ids = np.asarray(task_ids, np.int32)
    if len(task_ids) < 2:
        raise ValueError("other_task needs a suite of at least two tasks")
    tasks = np.asarray(bank.rollout_task)
    stored = np.asarray(bank.rollout_valid) & np.isin(tasks, task_ids)
    relabel = np.where(stored, task_ids[(np.searchsorted(task_ids, tasks) + 1) % len(task_ids)], tasks)
    embeddings = jax.vmap(instruction)(jnp.asarray(relabel, jnp.int32))
    return bank.replace(rollout_task=jnp.asarray(relabel, jnp.int32),
                        rollout_instruction=jnp.where(jnp.asarray(stored)[:, None], embeddings,
                                                      bank.rollout_instruction))


def emptied(bank: ExperienceBank) -> ExperienceBank:
    """A bank of the same shapes with nothing stored."""
    return bank_lib.create(bank.capacity, bank.token_shape, bank.action_shape, bank.instruction_dim,
                           bank.max_rollouts, num_tasks=bank.num_tasks, token_dtype=bank.tokens.dtype)


def variant_banks(bank: ExperienceBank, spec, rng) -> dict:
    """{variant: (Evaluator method, bank, the true task of each row's content)} for every variant of ``VARIANTS``
    (other_task only for a suite of several tasks, other_site only for a bank of several sites). The true tasks are
    the real bank's, so the retrieval report says what each variant really handed the actor."""
    truth = row_tasks(bank)
    rows, source = permutation(bank, rng)
    shuffled = truth.copy()
    shuffled[rows] = truth[source]
    variants = dict(real=(MAIN, bank, truth), permuted=(MAIN, permuted(bank, rng), shuffled))
    if len(spec.task_ids) > 1:
        variants["other_task"] = (MAIN, other_task(bank, spec.task_ids, spec.policy.instruction), truth)
    if len(stored_sites(bank)) > 1:
        variants["other_site"] = (MAIN, other_site(bank), truth)
    variants.update(empty=(MAIN, emptied(bank), truth), current_frame=(CURRENT_FRAME, bank, truth))
    return variants


def evaluate_suite(spec, run: dict, settings: EvalSettings, *, suite_index: int = 0) -> dict:
    """Every variant on one suite for the trained EFN run ``run`` (``runs.read_run``): the same waves of
    ``settings.wave_envs`` envs (same reset keys) until each task has ``settings.episodes_per_task`` episodes.
    Returns {variant: {summary, per_task}} and whether the real bank beats each other variant by more than both
    95% intervals."""
    loaded = runs.load_main(run, needs_retrieval=True)
    spec.check_shapes(loaded.config, f"checkpoint {run['path']!r}")
    bank = eval_bank(spec, loaded, settings)
    rng = jax.random.fold_in(jax.random.fold_in(jax.random.key(settings.seed), STREAM), suite_index)
    evaluator = Evaluator(spec.make_env(settings.wave_envs), spec.policy, loaded.config, loaded.params,
                          settings.wave_envs, spec.horizon, relation_token=spec.relation_token)
    task_ids = list(spec.task_ids)
    rows = {}
    for name, (method, variant, truth) in variant_banks(bank, spec, jax.random.fold_in(rng, 1)).items():
        result = evaluator.run(method, variant, rng, task_ids=task_ids, episodes_per_task=settings.episodes_per_task,
                               min_waves=settings.min_waves, grow=False, row_task=truth)
        rows[name] = dict(waves=result.waves, retrieval=retrieval_quality(result.retrieval),
                          **report.summarize_run(result, task_ids, spec.task_names))
    real = rows["real"]["summary"]
    beats = {name: gap_outside_intervals(real, r["summary"]) for name, r in rows.items() if name != "real"}
    return dict(checkpoint=run["path"], base=run["base"], identity=spec.identity, variants=rows, real_beats=beats,
                reads_retrieval=all(beats[k] for k in ("permuted", "other_task", "other_site") if k in beats))


def evaluate(make_spec, plan, settings: EvalSettings, out_dir: str, *, suite_order=None, command: str = "") -> dict:
    """The dependence table of every (suite, run) of ``plan`` (``runs.plan_suites``), written to ``out_dir`` as
    dependence.json and dependence.md; ``make_spec`` and ``suite_order`` as ``evaluation.evaluate`` takes them."""
    import json
    import os

    from efn_jax.errors import UsageError
    from efn_jax.learning.sharding import device_name

    os.makedirs(out_dir, exist_ok=True)
    order = list(suite_order or [s for s, _ in plan])
    suites = {}
    for suite, run in plan:
        try:
            spec = make_spec(suite, run["tasks"], base=run["base"])
        except (ValueError, ImportError) as e:
            raise UsageError(str(e)) from None
        suites[suite] = evaluate_suite(spec, run, settings, suite_index=order.index(suite))
    results = dict(command=command, device=device_name(), settings=settings.record(), suites=suites)
    with open(os.path.join(out_dir, "dependence.json"), "w") as f:
        json.dump(report.jsonable(results), f, indent=1)
        f.write("\n")
    with open(os.path.join(out_dir, "dependence.md"), "w") as f:
        f.write(markdown(results))
    return results


def markdown(results: dict) -> str:
    """The dependence table: one row per variant, success % [95% Wilson interval] per suite."""
    suites = results["suites"]
    lines = [f"# Does EFN read its retrieved experience? ({results['device']}, seed {results['settings']['seed']})",
             "", f"`{results['command']}`", "",
             "Success % [95% Wilson interval] of the frozen EFN policy, the same reset keys in every row, no bank "
             "growth.", "", "| Variant | " + " | ".join(s.capitalize() for s in suites) + " |",
             "|:---|" + "---:|" * len(suites)]
    for name in [v for v in VARIANTS if any(v in s["variants"] for s in suites.values())]:
        cells = []
        for s in suites.values():
            m = s["variants"].get(name, {}).get("summary")
            cells.append(f"{m['success']:.1f} [{m['ci_low']:.1f}, {m['ci_high']:.1f}]" if m else "-")
        label = "empty (residual off)" if name == "empty" else name
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "What each variant retrieved (% of the decisions that found a row: whose content is from the "
              "episode's own task, from a successful rollout; relation: cos of the target-to-gripper token in the "
              "current and the retrieved frame, 1 = the same relation):", "",
              "| Variant | suite | same task | from success | relation |", "|:---|:---|---:|---:|---:|"]
    for suite, s in suites.items():
        for name, v in s["variants"].items():
            q = v.get("retrieval")
            if q:
                rel = f"{q['relation_cos']:.3f}" if "relation_cos" in q else "-"
                lines.append(f"| {name} | {suite} | {q['same_task']:.1f} | {q['from_success']:.1f} | {rel} |")
    lines.append("")
    for suite, s in suites.items():
        verdict = "reads its retrieved experience" if s["reads_retrieval"] else (
            "does not depend on its retrieved experience (real is not above permuted, other_task and other_site, "
            "where present, outside their intervals)")
        above = ", ".join(k for k, v in s["real_beats"].items() if v) or "none"
        lines.append(f"- {suite}: the policy {verdict}; real is above: {above}.")
    return "\n".join(lines) + "\n"
