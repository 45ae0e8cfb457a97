"""Plot training success vs env steps for train.py runs, with the frozen base policy's and EFN's final
deterministic evaluation (from eval.json) as lines.

    python bench/learning_curve.py runs/spatial runs/long --out bench/results/learning_curve.png
"""
from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    fig, axes = plt.subplots(1, len(args.runs), figsize=(5 * len(args.runs), 3.6), squeeze=False)
    for ax, run in zip(axes[0], args.runs):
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
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
