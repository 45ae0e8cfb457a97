"""Semantic similarity sim(X, Y) in [0, 1]: entropic OT (Sinkhorn) on the token cosine matrix (App. B.2).

sim(X, Y) = (clip(sum_ij P_ij S_ij, -1, 1) + 1) / 2 with S = norm(X) norm(Y)^T and P the Sinkhorn plan of the
Gibbs kernel exp(S / eps_OT) with uniform marginals a = 1/L1, b = 1/L2 after ``n_iter`` iterations (each a
row then a column rescaling, starting from v = 1). Three implementations of the same iteration (``method``):

* ``"log"``: log-domain potentials, log u = log a - LSE_j(S/eps + log v) and its column twin (the reference).
* ``"exp"`` (default): the scaling form u = a / (K v), v = b / (K^T u) on the row-shifted kernel
  K_ij = exp((S_ij - max_j S_ij) / eps) in [e^(-2/eps), 1]; the shift is absorbed by u, so P = diag(u) K
  diag(v) is the same plan. Every iteration is two fused multiply-reduce passes (no exp, no log), unrolled.
  It needs e^(-2/eps) to be a normal float32, i.e. eps >= 1/40; smaller eps falls back to "log".
* ``"pallas"``: the "exp" iteration in a GPU kernel per pair (``efn_jax.retrieval.kernels``), one pass over K per
  iteration; elsewhere (CPU) it runs "exp". ``"pallas_interpret"`` runs the kernel in interpret mode (tests).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from efn_jax.memory.keys import token_cosine_matrix

METHODS = ("exp", "log", "pallas", "pallas_interpret")
EXP_MIN_EPS = 1.0 / 40.0  # e^(-2/eps) >= e^-80 ~ 1.8e-35, a normal float32


def _sinkhorn_log_potentials(log_kernel, n_iter: int):
    """Log-domain Sinkhorn with uniform marginals a = 1/L1, b = 1/L2 for a kernel exp(log_kernel).

    Each iteration rescales rows, then columns: log u = log a - LSE_j(log K + log v),
    log v = log b - LSE_i(log K + log u). Returns (log u [..., L1], log v [..., L2]).
    """
    l1, l2 = log_kernel.shape[-2:]
    log_a = -jnp.log(jnp.float32(l1))
    log_b = -jnp.log(jnp.float32(l2))
    log_v0 = jnp.zeros(log_kernel.shape[:-2] + (l2,), jnp.float32)

    def body(log_v, _):
        log_u = log_a - jax.nn.logsumexp(log_kernel + log_v[..., None, :], axis=-1)
        log_v = log_b - jax.nn.logsumexp(log_kernel + log_u[..., :, None], axis=-2)
        return log_v, None

    log_v, _ = jax.lax.scan(body, log_v0, None, length=n_iter - 1) if n_iter > 1 else (log_v0, None)
    log_u = log_a - jax.nn.logsumexp(log_kernel + log_v[..., None, :], axis=-1)
    log_v = log_b - jax.nn.logsumexp(log_kernel + log_u[..., :, None], axis=-2)
    return log_u, log_v


def shifted_kernel(s, eps_ot: float):
    """K = exp((S - max_j S) / eps): every row's largest entry is 1, the smallest >= e^(-2/eps)."""
    return jnp.exp((s - jnp.max(s, axis=-1, keepdims=True)) / eps_ot)


def sinkhorn_scalings(kernel, n_iter: int, unroll: int = 50):
    """``n_iter`` Sinkhorn iterations u = a / (K v), v = b / (K^T u) from v = 1 (uniform a, b). The products
    are written as multiply + sum, so they stay float32 reductions (a float32 matmul may run as TF32 on a
    GPU). ``unroll`` iterations per loop step (straight-line kernels instead of a device loop per iteration).
    Returns (u [..., L1], v [..., L2])."""
    l1, l2 = kernel.shape[-2:]
    a, b = 1.0 / l1, 1.0 / l2

    def body(carry, _):
        u = a / jnp.sum(kernel * carry[1][..., None, :], axis=-1)
        return (u, b / jnp.sum(kernel * u[..., :, None], axis=-2)), None

    lead = kernel.shape[:-2]
    init = (jnp.zeros(lead + (l1,), jnp.float32), jnp.ones(lead + (l2,), jnp.float32))
    (u, v), _ = jax.lax.scan(body, init, None, length=n_iter, unroll=min(unroll, n_iter))
    return u, v


def _method(method: str, eps_ot: float) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown Sinkhorn method {method!r}; use one of {METHODS}")
    if method == "pallas" and jax.default_backend() != "gpu":
        method = "exp"
    if method != "log" and eps_ot < EXP_MIN_EPS:
        return "log"  # the shifted kernel would underflow float32
    return method


def _plan_and_cosine(x, y, eps_ot: float, n_iter: int, method: str):
    if n_iter < 1:
        raise ValueError(f"n_iter must be >= 1, got {n_iter}")
    method = _method(method, eps_ot)
    if method in ("pallas", "pallas_interpret"):
        from efn_jax.retrieval import kernels

        return kernels.sinkhorn_plan_and_cosine(x, y, eps_ot, n_iter, interpret=method == "pallas_interpret")
    s = token_cosine_matrix(x, y)
    if method == "log":
        log_kernel = s / eps_ot
        log_u, log_v = _sinkhorn_log_potentials(log_kernel, n_iter)
        return jnp.exp(log_u[..., :, None] + log_kernel + log_v[..., None, :]), s
    kernel = shifted_kernel(s, eps_ot)
    u, v = sinkhorn_scalings(kernel, n_iter)
    return u[..., :, None] * kernel * v[..., None, :], s


def sinkhorn_plan(x, y, eps_ot: float = 0.05, n_iter: int = 50, method: str = "exp"):
    """Transport plan P [..., L1, L2] between token sets x [..., L1, C] and y [..., L2, C] under the Gibbs
    kernel exp(S / eps_ot), S the token cosine matrix, with ``n_iter`` Sinkhorn iterations (column
    marginals are exact after the last half-step, row marginals approximately uniform). App. B.2."""
    return _plan_and_cosine(x, y, eps_ot, n_iter, method)[0]


def sinkhorn_similarity(x, y, eps_ot: float = 0.05, n_iter: int = 50, method: str = "exp"):
    """sim(X, Y) = (clip(sum(P * S), -1, 1) + 1) / 2 in [0, 1], batched over (broadcast) leading dims
    (App. B.2). ``method`` picks the implementation of the same iteration (module docstring)."""
    method = _method(method, eps_ot)
    if method in ("pallas", "pallas_interpret"):
        from efn_jax.retrieval import kernels

        score = kernels.sinkhorn_score(x, y, eps_ot, n_iter, interpret=method == "pallas_interpret")
    else:
        plan, s = _plan_and_cosine(x, y, eps_ot, n_iter, method)
        score = jnp.sum(plan * s, axis=(-2, -1))
    return 0.5 * (jnp.clip(score, -1.0, 1.0) + 1.0)
