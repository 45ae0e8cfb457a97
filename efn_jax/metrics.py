"""Evaluation statistics: success rates with Wilson intervals and success-conditioned step counts."""
from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (returns (0, 1) for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(success, steps, finished=None) -> dict:
    """Success rate (%), its 95% Wilson interval, and mean steps over successful episodes."""
    success = np.asarray(success, bool)
    steps = np.asarray(steps, np.float64)
    if finished is not None:
        success = success & np.asarray(finished, bool)
    n, k = success.size, int(success.sum())
    lo, hi = wilson_interval(k, n)
    return dict(episodes=n, successes=k, success=100.0 * k / max(n, 1), ci_low=100.0 * lo, ci_high=100.0 * hi,
                steps=float(steps[success].mean()) if k else float("nan"))


def intervals_disjoint(a: dict, b: dict) -> bool:
    """True when a's 95% interval lies wholly above b's (a's lower bound above b's upper bound)."""
    return a["ci_low"] > b["ci_high"]


def gap_outside_intervals(a: dict, b: dict) -> bool:
    """True when a's success exceeds b's by more than either 95% half-width (the issues' bar)."""
    gap = a["success"] - b["success"]
    return gap > (a["success"] - a["ci_low"]) and gap > (b["ci_high"] - b["success"])


def pooled_success(epochs: list, last: int) -> dict:
    """Training success pooled over the last ``last`` epoch records of ``metrics.jsonl`` (their episodes summed: each
    record's ``success_rate`` x ``episodes``), with its Wilson interval, in percent as ``summarize``."""
    rows = epochs[-last:]
    episodes = int(sum(r["episodes"] for r in rows))
    successes = int(round(sum(r["success_rate"] * r["episodes"] for r in rows)))
    ok = np.arange(episodes) < successes
    return dict(summarize(ok, np.ones(episodes), np.ones(episodes, bool)), epochs=len(rows))
