"""Writes RESULTS.md from one eval.py results.json and the train.py runs it evaluated: our Table 1, the bar checked
cell by cell, the paper's OpenVLA rows for reference, and every command, seed, card and wall time that produced the
numbers.

    python bench/results_md.py --eval runs/efn-all/eval/results.json --train runs/efn-all --train runs/resact-all \\
        --out RESULTS.md [--notes NOTES.md]
    python bench/results_md.py --quick --out /tmp/RESULTS.md     # check of the script on the committed results
    python bench/results_md.py ... --tables bench/results/tables  # also the paper's tables from bench/gpu_queue.sh

``--notes`` includes a hand-written Markdown section (caveats, budgets, what was not run). The cells are formatted
by ``efn_jax.evaluation.report`` (as eval.py formats them). ``--tables DIR`` adds Table 1 over three training seeds, the
ablation table and App. C.1's growth comparison from the archives of ``bench/gpu_queue.sh``'s parts unpacked in DIR
(``DIR/<part>/...``; ``tables.py`` beside this script), each cell "not run" where its part's output is absent.

The bar: every EFN row beats the base policy on every suite with the gap outside both 95% intervals
(``efn_jax.metrics.gap_outside_intervals``: larger than each half-width; the stricter "intervals do not overlap" is
reported too), and on the average by at least 8 points of success with fewer steps.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

AVERAGE_GAIN = 8.0  # points of average success EFN must add over the base policy
SUITES = ("spatial", "object", "goal", "long")
# The paper's Table 1, block "Base: OpenVLA" (LIBERO; success %, steps), in the suite order above + Average.
# These are the paper's numbers on LIBERO with OpenVLA, not ours.
PAPER_OPENVLA = {
    "OpenVLA": (84.7, 119.5, 88.4, 163.7, 79.2, 121.5, 53.7, 275.9, 76.5, 160.2),
    "+kNN-RAG": (82.3, 125.1, 85.6, 171.2, 74.8, 128.3, 50.1, 282.7, 73.2, 166.4),
    "+ResAct": (86.1, 117.3, 89.7, 160.5, 82.5, 119.7, 58.4, 271.5, 79.2, 158.6),
    "+R2A": (87.5, 114.8, 91.1, 157.2, 84.6, 116.9, 63.2, 265.3, 81.6, 156.3),
    "+GC-TTT": (85.2, 121.9, 87.9, 165.8, 80.7, 123.6, 55.9, 277.1, 77.4, 162.8),
    "+EFN (Vol=300)": (88.5, 115.4, 91.3, 158.8, 85.7, 117.0, 72.1, 267.2, 84.4, 160.0),
    "+EFN (Vol=1000)": (89.9, 109.0, 92.2, 156.1, 89.2, 115.2, 76.5, 261.9, 87.0, 156.7),
}


def _num(x) -> float:
    """results.json stores NaN (no successful episode) as null."""
    return float("nan") if x is None else float(x)


def _summary(suite_results: dict, key: str) -> dict | None:
    entry = suite_results["methods"].get(key)
    return entry.get("summary") if entry else None


def check_bar(results: dict) -> dict:
    """{efn row key: {"suites": {suite: {gap, half_widths, overlap_free}}, "average_gain", "fewer_steps", "met"}}
    from an eval.py results dict."""
    from efn_jax.metrics import gap_outside_intervals

    suites = results["suites"]
    efn_keys = [k for k in results["average"] if k.startswith("efn")]
    base_avg = results["average"].get("base")
    out = {}
    for key in efn_keys:
        per_suite, ok = {}, True
        for name, s in suites.items():
            e, b = _summary(s, key), _summary(s, "base")
            if e is None or b is None:
                per_suite[name], ok = None, False
                continue
            beats = gap_outside_intervals(e, b)
            per_suite[name] = dict(gap=e["success"] - b["success"], beats=beats,
                                   overlap_free=e["ci_low"] > b["ci_high"])
            ok &= beats
        avg = results["average"][key] or {}
        gain = _num(avg.get("success")) - _num(base_avg["success"]) if base_avg else float("nan")
        fewer = bool(base_avg and _num(avg.get("steps")) < _num(base_avg["steps"]))
        complete = bool(avg.get("complete") and base_avg and base_avg["complete"])
        out[key] = dict(suites=per_suite, average_gain=gain, fewer_steps=fewer,
                        met=bool(ok and complete and gain >= AVERAGE_GAIN and fewer))
    return out


def _methods(results: dict) -> dict:
    """The method entries (label, vol, curve, ...) of the first suite; every suite has the same methods."""
    return next(iter(results["suites"].values()))["methods"]


def efn_keys_by_vol(results: dict) -> list[str]:
    """The EFN row keys of results.json, smallest --vol first."""
    vols = {k: _methods(results).get(k, {}).get("vol") or 0 for k in results["average"] if k.startswith("efn")}
    return sorted(vols, key=vols.get)


def check_order(results: dict) -> list[dict]:
    """The paper's expected order of the average success (Sec. 4): EFN (larger Vol) >= EFN (smaller Vol) >
    ResAct > base > kNN-RAG. One entry per adjacent pair present: {hi, lo, op, hi_success, lo_success, held}; held
    is None (the comparison was not run) for two EFN rows that are the same episodes (``same_episodes``)."""
    efn = efn_keys_by_vol(results)
    pairs = [(hi, lo, ">=") for lo, hi in zip(efn, efn[1:])]
    pairs += [(efn[0], "resact", ">")] if efn else []
    pairs += [("resact", "base", ">"), ("base", "knn_rag", ">")]
    out = []
    for hi, lo, op in pairs:
        a, b = results["average"].get(hi), results["average"].get(lo)
        if not a or not b:
            continue
        x, y = _num(a["success"]), _num(b["success"])
        held = None if same_episodes(results, [hi, lo]) else bool(x >= y if op == ">=" else x > y)
        out.append(dict(hi=hi, lo=lo, op=op, hi_success=x, lo_success=y, held=held))
    return out


def same_episodes(results: dict, keys: list[str]) -> bool:
    """Whether the EFN rows ``keys`` scored the same episodes on every suite: no cap took effect on a scored wave."""
    from efn_jax.evaluation.report import caps_never_bound

    if not all(k.startswith("efn") for k in keys):
        return False
    return all(caps_never_bound(s["methods"][k]["curve"]) for s in results["suites"].values() for k in keys
               if k in s["methods"])


def vol_lines(results: dict) -> list[str]:
    """Why EFN rows with different caps agree (or not), from their growth curves."""
    efn = efn_keys_by_vol(results)
    if len(efn) < 2:
        return []
    labels = {k: _methods(results)[k]["label"] for k in efn}
    if not same_episodes(results, efn):
        return [f"- The caps of {', '.join(labels.values())} took effect during scoring on at least one suite."]
    finals = "; ".join(f"{name}: " + ", ".join(
        f"Vol={s['methods'][k]['vol']} max {max(s['methods'][k]['final_bank']['per_task'].values())}"
        for k in efn if k in s["methods"]) for name, s in results["suites"].items())
    waves = "; ".join(f"{name}: " + " → ".join(str(w["stored_rollouts"]) for w in s["methods"][efn[0]]["curve"])
                      for name, s in results["suites"].items())
    differ = [name for name, s in results["suites"].items()
              if len({json.dumps(s["methods"][k]["final_bank"]["per_task"], sort_keys=True)
                      for k in efn if k in s["methods"]}) > 1]
    same = [name for name in results["suites"] if name not in differ]
    where = ("nowhere: the banks after the last wave are the same too" if not differ else
             f"only in the banks after the last wave, on {', '.join(differ)}"
             + (f"; on {', '.join(same)} those banks are the same too" if same else ""))
    return [f"- **{' and '.join(labels.values())} have identical episodes** on every suite: in every wave before the "
            "last, each admitted every successful rollout without replacing one, so no cap had any effect on a "
            f"scored episode. Stored rollouts at the start of each wave: {waves}. The caps differ {where} "
            f"(largest rollouts per task: {finals}). Separating the rows needs more growth before scoring "
            "(`eval.py --warmup_waves N`)."]


def recomputed(results: dict) -> dict:
    """``results`` with its averages and table cells computed again by ``efn_jax.evaluation.report`` from the per-suite
    summaries (NaN restored where results.json holds null), so a results.json written before a table fix gets its
    marks."""
    from efn_jax.evaluation import report

    suites = {name: dict(s, methods={k: dict(m, summary=dict(m["summary"], steps=_num(m["summary"]["steps"])))
                                     if "summary" in m else m for k, m in s["methods"].items()})
              for name, s in results["suites"].items()}
    out = dict(results, suites=suites, average={k: report.average(suites, k) for k in results["average"]})
    return dict(out, table=report.table(out))


def paper_table() -> str:
    header = "| Method (paper, OpenVLA on LIBERO) | " + " | ".join(
        f"{s.capitalize()} Succ. ↑ | {s.capitalize()} Step ↓" for s in (*SUITES, "average")) + " |"
    lines = [header, "|:---|" + "---:|" * 10]
    lines += [f"| {name} | " + " | ".join(f"{v:.1f}" for v in row) + " |" for name, row in PAPER_OPENVLA.items()]
    return "\n".join(lines)


def _train_lines(run_dir: str) -> list[str]:
    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    ev_path = os.path.join(run_dir, "eval.json")
    ev = {}
    if os.path.exists(ev_path):
        with open(ev_path) as f:
            ev = json.load(f)
    wall = ev.get("wall", {})
    cfg = saved["config"]
    lines = [f"- `{run_dir}` (suite {saved['suite']}, preset {cfg['name']}, seed {cfg['train']['seed']}, "
             f"{cfg['train']['num_envs']} envs, env version {saved.get('env_version')}) on {ev.get('device') or saved.get('device', '?')}:",
             f"  `{ev.get('command') or saved.get('command', '(command not recorded)')}`"]
    if wall:
        lines.append(f"  wall time: bank {wall.get('bank_s')} s, training {wall.get('train_s')} s (compile included), "
                     f"final evaluation {wall.get('eval_s')} s, total {wall.get('total_s')} s; "
                     f"{ev.get('env_steps', 0):,} env steps" + _grad_steps(run_dir))
    return lines


def _grad_steps(run_dir: str) -> str:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return ""
    with open(path) as f:
        rows = [line for line in f if line.strip()]
    return f", {int(json.loads(rows[-1]).get('grad_steps', 0)):,} gradient steps" if rows else ""


def render(results: dict, train_dirs: list[str], eval_path: str, out_path: str, notes: str = "",
           tables_dir: str | None = None) -> str:
    from efn_jax.evaluation import report

    results = recomputed(results)
    bar = check_bar(results)
    settings = results["settings"]
    met = bool(bar) and all(b["met"] for b in bar.values())
    lines = ["# Results: EFN on the MJX tabletop suites", "",
             f"**The bar {'is met' if met else 'is NOT met'}** (every EFN row above the base policy on every "
             f"suite with the gap outside both 95% intervals, and an average success at least {AVERAGE_GAIN:g} points "
             "above the base policy's with fewer steps). Measured by `eval.py` on "
             f"{results['device']}, evaluation seed {settings['seed']}; written by `bench/results_md.py` from "
             f"`{os.path.relpath(eval_path, os.path.dirname(os.path.abspath(out_path)))}`.", "",
             "## Our table (Table 1 layout)", "",
             "Succ.: success % [95% Wilson interval]; Step: mean decision steps of the successful episodes "
             "(decisions of our MJX suites: not comparable with the paper's Step column). " + report.AVERAGE_LEGEND, "",
             report.format_markdown(results["table"]), "", "## The bar, cell by cell", ""]
    for key, b in bar.items():
        cells = []
        for suite, c in b["suites"].items():
            cells.append(f"{suite} " + ("missing" if c is None else
                                        f"{c['gap']:+.1f} ({'beats' if c['beats'] else 'does not beat'} base"
                                        f"{', intervals disjoint' if c['overlap_free'] else ''})"))
        lines.append(f"- `{key}`: " + "; ".join(cells) + f"; average {b['average_gain']:+.1f} points, "
                     f"{'fewer' if b['fewer_steps'] else 'not fewer'} steps: **{'met' if b['met'] else 'not met'}**")
    lines += ["", "## Reading the table", ""]
    symbols = {">": "above", ">=": "at or above"}
    labels = {**report.LABELS, **{k: _methods(results)[k]["label"] for k in efn_keys_by_vol(results)}}
    for o in check_order(results):
        lines.append(f"- The paper's order, {labels.get(o['hi'], o['hi'])} {symbols[o['op']]} "
                     f"{labels.get(o['lo'], o['lo'])} on average: {o['hi_success']:.1f} vs {o['lo_success']:.1f}, "
                     + ("**not run: the two rows are the same episodes**" if o["held"] is None else
                        f"**{'held' if o['held'] else 'not held'}**"))
    lines += vol_lines(results)
    if notes:
        lines += ["", "## Notes", "", notes.strip()]
    if tables_dir is not None:
        from tables import tables_markdown  # beside this script, as _util

        lines += ["", tables_markdown(tables_dir, os.path.dirname(os.path.abspath(out_path)))]
    lines += ["", "## Figures", "", "Per suite, from `eval.py` (EFN with the largest Vol): success vs stored rollouts "
              "during live growth; the Eq. 13 reward terms along one rollout; base vs corrected latent actions "
              "(2-D PCA); top-k scores vs sampling probability.", ""]
    eval_dir = os.path.dirname(os.path.abspath(eval_path))
    for suite, s in results["suites"].items():
        links = [f"[{kind}]({os.path.relpath(os.path.join(eval_dir, rel), os.path.dirname(os.path.abspath(out_path)))})"
                 for kind, rel in s.get("plots", {}).items()]
        if links:
            lines.append(f"- {suite}: " + ", ".join(links))
    lines += ["", "## The paper's numbers, for reference only", "",
              "Copied from the paper's Table 1 (block \"Base: OpenVLA\"): **the paper's results on LIBERO with "
              "OpenVLA, not ours**; our suites, base policy and step unit differ.", "", paper_table(), "",
              "## How these numbers were made", "", "Training runs:"]
    for run_dir in train_dirs:
        lines += _train_lines(run_dir)
    lines += ["", "Evaluation:", f"- `{results['command']}` on {results['device']}, total {results.get('wall_s')} s"]
    for suite, s in results["suites"].items():
        lines.append(f"  - {suite}: {s.get('wall_s')} s, checkpoint `{s['checkpoint']}`, offline bank "
                     f"{s['offline_bank']['rollouts']} rollouts")
    lines.append("")
    return "\n".join(lines)


QUICK = os.path.join(REPO, "bench", "results", "table1")  # the committed Table 1 runs --quick renders


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval", default=None, help="eval.py results.json (required unless --quick)")
    ap.add_argument("--train", action="append", default=[], help="train.py run directory (repeat)")
    ap.add_argument("--out", default=None, help="default: RESULTS.md at the repo root (quick: a temporary file)")
    ap.add_argument("--notes", default=None, help="a Markdown file of hand-written notes, included as a section")
    ap.add_argument("--tables", default=None, help="the unpacked archives of bench/gpu_queue.sh's table parts: adds "
                    "Table 1 over seeds, the ablation table and App. C.1's growth table ('not run' where absent)")
    ap.add_argument("--quick", action="store_true", help=f"render the committed runs under {os.path.relpath(QUICK)}"
                    " (a check of the script)")
    args = ap.parse_args(argv)
    if args.quick:
        args.eval = args.eval or os.path.join(QUICK, "eval", "results.json")
        args.train = args.train or [os.path.join(QUICK, "efn-all"), os.path.join(QUICK, "resact-all")]
        args.tables = args.tables or os.path.join(REPO, "bench", "results", "tables")
        args.out = args.out or os.path.join(tempfile.mkdtemp(prefix="efn-results-md-"), "RESULTS.md")
    elif args.eval is None:
        ap.error("--eval is required (or --quick)")
    args.out = args.out or os.path.join(REPO, "RESULTS.md")
    with open(args.eval) as f:
        results = json.load(f)
    notes = ""
    if args.notes:
        with open(args.notes) as f:
            notes = f.read()
    from _util import write_text  # here: tests import this file by its path, without bench/ on sys.path

    text = render(results, args.train, args.eval, args.out, notes, args.tables)
    write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
