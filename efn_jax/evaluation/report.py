"""The results of a frozen evaluation as the paper's Table 1 (Sec. 4): rows in the paper's order, per-suite
success with Wilson intervals and success-conditioned steps, the Average column, and the console, Markdown and
JSON forms ``eval.py`` writes."""
from __future__ import annotations

import math

from efn_jax import learners
from efn_jax.metrics import summarize

# Each method's row label: the base policy's, kNN-RAG's, and each learner's declared one
LABELS = {"base": "Base", "knn_rag": "+kNN-RAG",
          **{name: learners.get(name).declaration.label for name in learners.names()}}
# the rows that grow the bank under the largest Vol: kNN-RAG, and the learners declared to grow but the main one
GROWING = ("knn_rag",) + tuple(n for n in learners.names() if learners.get(n).declaration.grows
                               and not learners.get(n).declaration.main)
AVERAGE_LEGEND = "Average: mean of the suite columns (* = not every suite; for Step, of the suites with a success)."


def method_rows(methods: list[str], vols: list[int]) -> list[tuple[str, str, str, int | None]]:
    """[(row key, method, label, vol)] in the paper's order."""
    rows = []
    for m in methods:
        if is_main(m):
            rows += [(f"{m}_vol{v}", m, f"{LABELS[m]} (Vol={v})", v) for v in vols]
        else:
            rows.append((m, m, LABELS[m], max(vols) if m in GROWING else None))
    return rows


def is_main(method: str) -> bool:
    """Whether ``method`` has a row per Vol (the main learner's: the bank's cap is what it is scored against)."""
    learner = learners.find(method)
    return learner is not None and learner.declaration.main


def summarize_run(run, task_ids, task_names) -> dict:
    """The summary of a ``MethodRun`` over all its episodes and per task (``task_names`` in ``task_ids`` order)."""
    per_task = {}
    for t, name in zip(task_ids, task_names):
        m = run.task_id == t
        per_task[name] = summarize(run.success[m], run.steps[m], run.finished[m])
    return dict(summary=summarize(run.success, run.steps, run.finished), per_task=per_task)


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


def row_keys(suites: dict) -> list[str]:
    """Every row key of the suites' results, in first-seen order."""
    keys = []
    for s in suites.values():
        keys += [k for k in s["rows"] if k not in keys]
    return keys


def table(results: dict) -> dict:
    """{"columns": [suite names..., "Average"], "rows": [[label, succ, step, succ, step, ...]]}: the cells of
    Table 1 as strings (deterministic for a given seed)."""
    suites = results["suites"]
    rows = []
    for key in row_keys(suites):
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
           f"waves of {s['wave_envs']} envs ({s['warmup_waves']} unscored warm-up waves of growth first); growth "
           f"admits {s['admit']} rollouts ({s['success_detector']} success flag), retention {s['retention']}, Vol "
           f"{s['vol']} rollouts per task; retrieval "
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
        out += retrieval_markdown(r)
        out += volume_markdown(r.get("volume_curve") or [])
        for name, path in r.get("plots", {}).items():
            out.append(f"![{suite} {name}]({path})")
        out.append("")
    return "\n".join(out)


def caps_never_bound(curve: list) -> bool:
    """True when a growth curve shows every offered rollout admitted without replacing one (stored count grows by
    the admitted count) in every wave but the last: the per-task cap had no effect on any scored episode."""
    for w, nxt in zip(curve, curve[1:]):
        if w["admitted"] != w["offered"] or nxt["stored_rollouts"] != w["stored_rollouts"] + w["admitted"]:
            return False
    return True


def retrieval_markdown(suite: dict) -> list[str]:
    """What the retrieval-based rows retrieved (lines; ``evaluator.retrieval_quality``), over their scored
    decisions and those of the volume curve."""
    rows = [(v["label"], v["retrieval"]) for v in suite["methods"].values() if v.get("retrieval")]
    rows += [(f"{p['method']} V={p['rollouts']}", p["retrieval"]) for p in suite.get("volume_curve") or []
             if p.get("retrieval") and p["retrieval"]["retrieved"] > 0]
    if not rows:
        return []
    out = ["Retrieval (% of decisions that found a row; of those, % from the episode's own task and from a successful "
           "rollout; relation: mean cos of the target-to-gripper token in the current and the retrieved frame):", "",
           "| Row | found | same task | from success | relation |", "|:---|---:|---:|---:|---:|"]
    for label, q in rows:
        rel = f"{q['relation_cos']:.3f}" if "relation_cos" in q else "-"
        out.append(f"| {label} | {q['retrieved']:.1f} | {q['same_task']:.1f} | {q['from_success']:.1f} | {rel} |")
    return out + [""]


def volume_markdown(points: list) -> list[str]:
    """The volume curve as a table (lines): success % [95% Wilson interval] per method and V, where V rollouts per
    task and site are stored and nothing grows."""
    if not points:
        return []
    methods = list(dict.fromkeys(p["method"] for p in points))
    vols = sorted({p["rollouts"] for p in points})
    cell = {(p["method"], p["rollouts"]): p["summary"] for p in points}
    out = ["Frozen, no growth, from a bank of V rollouts per task and site:", "",
           "| V | " + " | ".join(LABELS.get(m, m) for m in methods) + " |",
           "|---:|" + "---:|" * len(methods)]
    for v in vols:
        cells = [cell.get((m, v)) for m in methods]
        out.append(f"| {v} | " + " | ".join(f"{c['success']:.1f} [{c['ci_low']:.1f}, {c['ci_high']:.1f}]" if c else "-"
                                            for c in cells) + " |")
    return out + [""]


def jsonable(x):
    """NaN -> None (strict JSON), NumPy scalars -> Python."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
