"""Plot training success vs env steps for train.py runs, with the frozen base policy's and EFN's final
deterministic evaluation (from eval.json) as lines.

    python bench/probes/learning_curve.py runs/spatial runs/long --out bench/results/learning_curve.png
    python bench/probes/learning_curve.py --quick --out /tmp/learning_curve.png   # made-up runs, a check
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def made_up_runs() -> list[str]:
    """Two run directories in the layout train.py writes (metrics.jsonl, eval.json): one with its final evaluation,
    one that skipped it (``--eval_episodes 0``)."""
    root = tempfile.mkdtemp(prefix="efn-learning-curve-")
    runs = []
    for name, evaluated in (("efn-spatial", True), ("efn-long", False)):
        run = os.path.join(root, name)
        os.makedirs(run)
        with open(os.path.join(run, "metrics.jsonl"), "w") as f:
            for epoch in range(1, 6):
                f.write(json.dumps(dict(epoch=epoch, env_steps=epoch * 51_200, success_rate=0.5 + 0.05 * epoch)) + "\n")
        ev = dict(suite=name.split("-")[1])
        if evaluated:
            ev.update(base=dict(success=70.0, ci_low=67.1, ci_high=72.7, episodes=1024),
                      efn=dict(success=85.0, ci_low=82.7, ci_high=87.0, episodes=1024))
        with open(os.path.join(run, "eval.json"), "w") as f:
            json.dump(ev, f)
        runs.append(run)
    return runs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="*", help="train.py run directories")
    ap.add_argument("--quick", action="store_true", help="plot two made-up runs (a check of the script)")
    ap.add_argument("--out", required=True, help="the figure (PNG)")
    args = ap.parse_args(argv)
    if args.quick == bool(args.runs):
        ap.error("give run directories or --quick")
    runs = made_up_runs() if args.quick else args.runs
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 3.6), squeeze=False)
    for ax, run in zip(axes[0], runs):
        with open(os.path.join(run, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f]
        with open(os.path.join(run, "eval.json")) as f:
            ev = json.load(f)
        steps = [r["env_steps"] / 1e6 for r in rows]
        ax.plot(steps, [100 * r["success_rate"] for r in rows], label="training episodes (stochastic policy)")
        for name, style in (("base", "--"), ("efn", "-.")):
            r = ev.get(name)  # absent when train.py skipped its final evaluation (--eval_episodes 0)
            if r:
                ax.axhline(r["success"], linestyle=style, color="k" if name == "base" else "C3",
                           label=f"{name} eval {r['success']:.1f}% [{r['ci_low']:.1f}, {r['ci_high']:.1f}]")
        evaluated = f"{ev['efn']['episodes']} eval episodes" if "efn" in ev else "final evaluation skipped"
        ax.set_title(f"{os.path.basename(os.path.normpath(run))} ({ev.get('suite', '?')}): {evaluated}", fontsize=9)
        ax.set_xlabel("env decision steps (M)")
        ax.set_ylabel("success %")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
