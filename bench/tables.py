"""The paper's tables from the outputs of ``bench/gpu_queue.sh``'s table parts, as Markdown for RESULTS.md
(``bench/results_md.py --tables DIR``): Table 1 over three training seeds (object, long), the ablation table, and
App. C.1's success-only vs all-rollout growth. DIR holds the parts' archives unpacked, ``DIR/<part>/...`` as
gpu_queue.sh packs them; a cell whose part has not run (or left no results) reads "not run".

A success cell is the mean ± standard deviation of the success % over the training seeds that ran, then the 95%
Wilson interval of all their episodes pooled; a Step cell is the mean over those seeds of the success-conditioned
mean steps. Two EFN rows whose caps never bound during any scored wave of any seed are the same episodes: the
order between them is "not run", never "held".

    python bench/tables.py DIR        # prints the three tables
"""
from __future__ import annotations

import json
import os
import statistics
import sys

SUITES = ("object", "long")
SEEDS = (0, 1, 2)
LEARNERS = ("efn", "resact", "r2a", "gcttt")
EVAL_SEED = 1000  # + the training seed (gpu_queue.sh)
T1_ROWS = (("base", "Base"), ("knn_rag", "+kNN-RAG"), ("resact", "+ResAct"), ("r2a", "+R2A"), ("gcttt", "+GC-TTT"),
           ("efn_vol300", "+EFN (Vol=300)"), ("efn_vol1000", "+EFN (Vol=1000)"))
# the paper's Table 1 (every block): the order of the average success, best first
PAPER_ORDER = ("efn_vol1000", "efn_vol300", "r2a", "resact", "gcttt", "base", "knn_rag")
ABLATIONS = (("no_sac", "w/o SAC"), ("no_dense", "w/o dense rewards (env reward)"),
             ("no_instruction", "w/o instruction filter"), ("no_efficiency", "w/o efficiency prior"),
             ("no_anti_idle", "w/o anti-idle"), ("direct_action", "direct action (no residual)"),
             ("no_success_bonus", "w/o success bonus (Eq. 13 alone)"))
GROWTH = (("success_env", "success-only, env success flag"), ("success_similarity", "success-only, similarity detector"),
          ("all_env", "all rollouts, env success flag"), ("all_similarity", "all rollouts, similarity detector"))
FULL = "efn_vol1000"  # the EFN row the ablations and the growth modes are scored as
NOT_RUN = "not run"


def _json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _summary(results, suite: str, key: str):
    """The row's summary in an eval.py results.json (None where it is absent or was skipped)."""
    if not results:
        return None
    return results.get("suites", {}).get(suite, {}).get("methods", {}).get(key, {}).get("summary")


def _entry(results, suite: str, key: str):
    return ((results or {}).get("suites", {}).get(suite, {}).get("methods", {}) or {}).get(key)


def t1_results(d: str, suite: str, seed: int):
    return _json(os.path.join(d, f"t1_{suite}_s{seed}_eval", "eval", "results.json"))


def _steps(x) -> float | None:
    return None if x is None or x != x else float(x)


def cell(summaries: list) -> tuple[str, str, float | None]:
    """(success cell, step cell, mean success or None) over the seeds' summaries."""
    from efn_jax.metrics import wilson_interval

    if not summaries:
        return NOT_RUN, NOT_RUN, None
    rates = [float(s["success"]) for s in summaries]
    mean = statistics.mean(rates)
    lo, hi = wilson_interval(sum(int(s["successes"]) for s in summaries), sum(int(s["episodes"]) for s in summaries))
    spread = f" ± {statistics.stdev(rates):.1f}" if len(rates) > 1 else ""
    seeds = "" if len(rates) == len(SEEDS) else f" ({len(rates)} of {len(SEEDS)} seeds)"
    steps = [x for x in (_steps(s.get("steps")) for s in summaries) if x is not None]
    return (f"{mean:.1f}{spread} [{100 * lo:.1f}, {100 * hi:.1f}]{seeds}",
            f"{statistics.mean(steps):.1f}" if steps else "—", mean)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|:---|" + "---:|" * (len(header) - 1)] + \
        ["| " + " | ".join(r) + " |" for r in rows]


def _budgets(d: str, suite: str) -> list[str]:
    """One line per learner: the env and gradient steps each seed's run recorded (metrics.jsonl's last epoch)."""
    lines = []
    for learner in LEARNERS:
        seen = []
        for seed in SEEDS:
            name = f"t1-{suite}-{learner}-s{seed}"
            path = os.path.join(d, f"t1_{suite}_s{seed}_{learner}", name, "metrics.jsonl")
            try:
                with open(path) as f:
                    last = json.loads([line for line in f if line.strip()][-1])
                seen.append(f"s{seed}: {int(last['env_steps']):,} / {int(last['grad_steps']):,}")
            except (OSError, ValueError, IndexError, KeyError):
                seen.append(f"s{seed}: {NOT_RUN}")
        lines.append(f"  - {learner}: " + "; ".join(seen))
    return lines


def table1(d: str) -> list[str]:
    from efn_jax.evaluation.report import caps_never_bound

    per_key = {key: {suite: [] for suite in SUITES} for key, _ in T1_ROWS}
    same = {suite: [] for suite in SUITES}  # per seed: the two EFN rows scored the same episodes
    for suite in SUITES:
        for seed in SEEDS:
            results = t1_results(d, suite, seed)
            for key, _ in T1_ROWS:
                s = _summary(results, suite, key)
                if s is not None:
                    per_key[key][suite].append(s)
            efn = [_entry(results, suite, k) for k in ("efn_vol300", "efn_vol1000")]
            if all(e and "curve" in e for e in efn):
                same[suite].append(all(caps_never_bound(e["curve"]) for e in efn))
    rows, averages = [], {}
    for key, label in T1_ROWS:
        cells, means = [label], []
        for suite in SUITES:
            succ, step, mean = cell(per_key[key][suite])
            cells += [succ, step]
            means.append(mean)
        averages[key] = statistics.mean(means) if all(m is not None for m in means) else None
        cells.append(NOT_RUN if averages[key] is None else f"{averages[key]:.1f}")
        rows.append(cells)
    header = ["Method"] + [h for s in SUITES for h in (f"{s.capitalize()} Succ. ↑", f"{s.capitalize()} Step ↓")] + \
        ["Average Succ. ↑"]
    efn_same = all(same[s] and all(same[s]) for s in SUITES)
    labels = dict(T1_ROWS)
    order = []
    for hi, lo in zip(PAPER_ORDER, PAPER_ORDER[1:]):
        a, b = averages[hi], averages[lo]
        if {hi, lo} == {"efn_vol300", "efn_vol1000"} and efn_same:
            verdict = "not run: the two rows are the same episodes in every seed"
        elif a is None or b is None:
            verdict = NOT_RUN
        else:
            verdict = "held" if (a >= b if hi.startswith("efn") and lo.startswith("efn") else a > b) else "not held"
        shown = "" if a is None or b is None else f": {a:.1f} vs {b:.1f}"
        order.append(f"- {labels[hi]} {'at or above' if lo.startswith('efn') else 'above'} {labels[lo]} on "
                     f"average{shown}, **{verdict}**")
    return (["## Table 1 over three training seeds", "",
             "Object and long (the suites the queue runs first). Each learner trained three times (training seeds "
             "0, 1, 2) with one budget counted in env and gradient steps (`bench/gpu_queue.sh`'s T1_STEPS, 614,400 env "
             "steps at 1,024 envs under `--preset fast`: 19,200 gradient steps), each seed's four runs evaluated together with evaluation seed "
             f"{EVAL_SEED} + the training seed (fixed before the runs; no tuning run used it). Succ.: mean ± "
             "standard deviation over the seeds, [the 95% Wilson interval of all their episodes pooled]; Step: mean "
             "over the seeds of the success-conditioned mean decision steps. Average: mean of the suite columns.", ""]
            + _table(header, rows) + ["", "The paper's order of the average success:", ""] + order
            + ["", "Training budgets (env steps / gradient steps of each run):", ""]
            + [line for suite in SUITES for line in [f"- {suite}:"] + _budgets(d, suite)])


def ablation_table(d: str, suite: str = "object") -> list[str]:
    def summaries(path_of):
        return [s for s in (_summary(_json(path_of(seed)), suite, FULL) for seed in SEEDS) if s is not None]

    t1 = lambda key: [s for s in (_summary(t1_results(d, suite, seed), suite, key) for seed in SEEDS) if s is not None]
    rows = [["Base", *cell(t1("base"))[:2]]]
    full = cell(t1(FULL))
    for name, label in ABLATIONS:
        got = cell(summaries(lambda seed: os.path.join(d, f"abl_{suite}_{name}_s{seed}", "eval", "results.json")))
        delta = "—" if got[2] is None or full[2] is None else f"{got[2] - full[2]:+.1f}"
        rows.append([label, got[0], got[1], delta])
    rows[0].append("—")
    rows.append(["EFN (full, Table 1's Vol=1000 row)", full[0], full[1], "—"])
    header = ["Method", f"{suite.capitalize()} Succ. ↑", f"{suite.capitalize()} Step ↓", "Succ. vs full"]
    return (["## Ablations", "",
             f"The paper's ablation table on {suite}: EFN trained with one part removed (`train.py --ablation NAME`, "
             "`efn_jax.config.ABLATIONS`), Table 1's budget and training seeds, scored as Table 1 scores EFN at "
             "Vol=1000 (same evaluation seeds and settings, so each row compares with the full row, which is "
             "Table 1's). w/o SAC: the actor stays, deterministic and without the entropy term (the paper's "
             "\"value-style critic without the entropy-regularized actor update\"; a critic-only controller would "
             "need the critic at deployment). w/o anti-idle removes the lazy penalty, the motion term stays. "
             "Direct action: the actor outputs the whole latent action (range ±4.5, every control). w/o success "
             "bonus: the `fast` preset's bonus removed, Eq. 13 alone.", ""] + _table(header, rows))


def growth_table(d: str, suite: str = "object") -> list[str]:
    rows = []
    for mode, label in GROWTH:
        found = [_entry(_json(os.path.join(d, f"growth_{suite}_s{seed}", mode, "results.json")), suite, FULL)
                 for seed in SEEDS]
        found = [e for e in found if e and "summary" in e]
        succ, step, _ = cell([e["summary"] for e in found])
        stored = [e["final_bank"]["rollouts"] for e in found if "final_bank" in e]
        rows.append([label, succ, step, f"{statistics.mean(stored):,.0f}" if stored else NOT_RUN])
    header = ["Growth", f"{suite.capitalize()} Succ. ↑", f"{suite.capitalize()} Step ↓", "Rollouts stored at the end"]
    return (["## Growth at deployment: success-only vs all rollouts (App. C.1)", "",
             f"Table 1's EFN runs on {suite} (Vol=1000, three warm-up waves of growth before two scored waves), "
             "their live bank grown with the successful rollouts only or with every finished one; success judged by "
             "the env's flag or by App. C.1's detector (the final frame's similarity to stored successful final "
             "frames).", ""] + _table(header, rows))


def tables_markdown(d: str, relative_to: str | None = None) -> str:
    where = d if relative_to is None else os.path.relpath(d, relative_to)
    lines = [f"The three tables below are written by `bench/tables.py` from `{where}` (the archives of "
             "`bench/gpu_queue.sh`'s parts t1_*, abl_* and growth_*, unpacked).", ""]
    return "\n".join(lines + table1(d) + [""] + ablation_table(d) + [""] + growth_table(d))


if __name__ == "__main__":
    print(tables_markdown(sys.argv[1] if len(sys.argv) > 1 else os.path.join("bench", "results", "tables")))
