"""Evaluation figures (matplotlib, Agg backend; host-side NumPy inputs, PNG outputs).

* ``plot_growth``: success vs number of stored rollouts during live growth, one point per wave (the paper's
  "performance vs bank volume").
* ``plot_reward_decomposition``: the Eq. 13 terms along one rollout (the paper's Fig. 4).
* ``plot_residual_pca``: base vs corrected latent actions in a 2-D PCA projection with residual arrows (Fig. 5).
* ``plot_topk``: the top-k combined similarity scores vs their softmax sampling probabilities (App. Fig. B.1).
* ``plot_volume_curve``: frozen success vs the rollouts per task the bank starts with (the paper's "threeplots").
"""
from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

_TERMS = (("absolute", "w_abs·a (absolute)"), ("progress", "w_prog·[p]+ (progress)"), ("motion", "w_mot·m (motion)"),
          ("lazy", "−w_lazy·s_next·n·s_stay (anti-idle)"), ("time", "−λ_time"))


def _save(fig, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_growth(curves: dict, path: str, title: str = "", baselines: dict | None = None) -> str:
    """``curves``: label -> list of {"stored_rollouts", "success", "warmup"} per wave (warm-up waves drawn
    hollow); ``baselines``: label -> success % drawn as horizontal lines (methods without growth)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (label, curve) in enumerate(curves.items()):
        x = [c["stored_rollouts"] for c in curve]
        y = [c["success"] for c in curve]
        ax.plot(x, y, color=f"C{i}", label=label)
        warm = np.array([bool(c.get("warmup", False)) for c in curve], bool)
        x, y = np.asarray(x), np.asarray(y)
        ax.scatter(x[~warm], y[~warm], color=f"C{i}", zorder=3)
        if warm.any():
            ax.scatter(x[warm], y[warm], facecolors="none", edgecolors=f"C{i}", zorder=3)
    for i, (label, value) in enumerate((baselines or {}).items()):
        if value is not None and np.isfinite(value):
            ax.axhline(value, linestyle="--", color=f"C{len(curves) + i}", label=label)
    warmups = any(c.get("warmup", False) for curve in curves.values() for c in curve)
    ax.set_xlabel("stored rollouts in the bank (start of wave)" + ("; hollow: unscored warm-up waves" if warmups
                                                                  else ""))
    return _finish(fig, ax, path, "success of the wave (%)", title or "success vs bank volume during live growth")


def _finish(fig, ax, path: str, ylabel: str, title: str) -> str:
    """A success plot's y axis (percent, 0 to 100), title, grid and legend; saved to ``path``."""
    ax.set_ylabel(ylabel)
    ax.set_ylim(-2, 102)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_volume_curve(points: list, path: str, title: str = "") -> str:
    """``points``: [{"method", "rollouts", "summary": {"success", "ci_low", "ci_high"}}]; one line per method with
    its 95% Wilson intervals, on a symmetric-log x axis (so V = 0 has a place)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, method in enumerate(dict.fromkeys(p["method"] for p in points)):
        mine = sorted((p for p in points if p["method"] == method), key=lambda p: p["rollouts"])
        x = np.array([p["rollouts"] for p in mine], float)
        y = np.array([p["summary"]["success"] for p in mine])
        err = np.array([[p["summary"]["success"] - p["summary"]["ci_low"] for p in mine],
                        [p["summary"]["ci_high"] - p["summary"]["success"] for p in mine]])
        ax.errorbar(x, y, yerr=err, color=f"C{i}", marker="o", capsize=3, label=method)
    ax.set_xscale("symlog", linthresh=1)
    ax.set_xlabel("stored rollouts per task and site (no growth)")
    return _finish(fig, ax, path, "success (%), 95% Wilson interval", title or "success vs stored experience")


def plot_reward_decomposition(terms: dict, path: str, title: str = "") -> str:
    """``terms``: arrays over steps with keys ``absolute``, ``progress``, ``motion``, ``lazy``, ``time``,
    ``reward`` (clipped total) and, optionally, ``s_next``, ``s_cur``, ``s_stay`` (drawn in a second panel)."""
    sims = [k for k in ("s_next", "s_cur", "s_stay") if k in terms]
    fig, axes = plt.subplots(2 if sims else 1, 1, figsize=(7, 6 if sims else 3.5), sharex=True, squeeze=False)
    ax = axes[0, 0]
    steps = np.arange(len(np.asarray(terms["reward"])))
    for key, label in _TERMS:
        if key in terms:
            ax.plot(steps, np.asarray(terms[key]), label=label)
    ax.plot(steps, np.asarray(terms["reward"]), color="k", linewidth=2, label="r_t (clipped total)")
    ax.axhline(0.0, color="grey", linewidth=0.5)
    ax.set_ylabel("reward term")
    ax.set_title(title or "reward decomposition along one rollout (Eq. 13)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    if sims:
        ax2 = axes[1, 0]
        for key in sims:
            ax2.plot(steps, np.asarray(terms[key]), label=key)
        ax2.set_ylabel("Sinkhorn similarity")
        ax2.legend(fontsize=7)
        ax2.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("decision step t")
    return _save(fig, path)


def pca_2d(points: np.ndarray):
    """(mean [D], components [2, D]) of the rows of ``points [N, D]`` (NumPy SVD)."""
    points = np.asarray(points, np.float64)
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    comps = np.zeros((2, points.shape[1]))
    comps[:min(2, vt.shape[0])] = vt[:2]
    return mean, comps


def plot_residual_pca(base: np.ndarray, corrected: np.ndarray, path: str, title: str = "",
                      max_arrows: int = 200) -> str:
    """Base latent actions ``[N, D]`` and the corrected ones ``[N, D]`` (flattened T_a*D_a), projected on the
    first two principal components of both together, with an arrow base -> corrected per step."""
    base, corrected = np.asarray(base, np.float64), np.asarray(corrected, np.float64)
    mean, comps = pca_2d(np.concatenate([base, corrected]))
    pb, pc = (base - mean) @ comps.T, (corrected - mean) @ comps.T
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(pb[:, 0], pb[:, 1], s=10, alpha=0.6, label="base a⁽⁰⁾")
    ax.scatter(pc[:, 0], pc[:, 1], s=10, alpha=0.6, label="corrected a⁽⁰⁾ + Δa")
    idx = np.linspace(0, len(pb) - 1, min(max_arrows, len(pb))).astype(int) if len(pb) else []
    for i in idx:
        d = pc[i] - pb[i]
        if np.hypot(*d) > 0:
            ax.annotate("", xy=pc[i], xytext=pb[i], arrowprops=dict(arrowstyle="->", color="grey", alpha=0.5, lw=0.7))
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.set_title(title or "residual corrections in latent-action PCA space")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_topk(scores: np.ndarray, probs: np.ndarray, path: str, title: str = "") -> str:
    """Top-k combined scores s~ (left) and their softmax(s~/tau) sampling probabilities (right); rows with no
    candidate (score -inf) are left out."""
    scores, probs = np.asarray(scores, np.float64), np.asarray(probs, np.float64)
    keep = np.isfinite(scores)
    scores, probs = scores[keep], probs[keep]
    ranks = np.arange(1, len(scores) + 1)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3.5))
    a1.bar(ranks, scores, color="C0")
    if len(scores):
        lo, hi = float(scores.min()), float(scores.max())
        pad = max(1e-3, 0.1 * (hi - lo))
        a1.set_ylim(lo - pad, hi + pad)
    a1.set_xlabel("rank in top-k")
    a1.set_ylabel("combined score s~ (λ·cos + (1−λ)·g)")
    a2.bar(ranks, probs, color="C1")
    a2.set_xlabel("rank in top-k")
    a2.set_ylabel("sampling probability")
    a2.set_ylim(0, 1)
    fig.suptitle(title or "top-k similarity vs sampling probability")
    return _save(fig, path)
