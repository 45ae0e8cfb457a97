"""Semantic similarity sim(X, Y) in [0, 1]: log-domain Sinkhorn on the token cosine matrix (App. B.2)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from efn_jax.keys import token_cosine_matrix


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


def _plan_and_cosine(x, y, eps_ot: float, n_iter: int):
    if n_iter < 1:
        raise ValueError(f"n_iter must be >= 1, got {n_iter}")
    s = token_cosine_matrix(x, y)
    log_kernel = s / eps_ot
    log_u, log_v = _sinkhorn_log_potentials(log_kernel, n_iter)
    return jnp.exp(log_u[..., :, None] + log_kernel + log_v[..., None, :]), s


def sinkhorn_plan(x, y, eps_ot: float = 0.05, n_iter: int = 50):
    """Transport plan P [..., L1, L2] between token sets x [..., L1, C] and y [..., L2, C] under the Gibbs
    kernel exp(S / eps_ot), S the token cosine matrix, with ``n_iter`` Sinkhorn iterations (column
    marginals are exact after the last half-step, row marginals approximately uniform)."""
    return _plan_and_cosine(x, y, eps_ot, n_iter)[0]


def sinkhorn_similarity(x, y, eps_ot: float = 0.05, n_iter: int = 50):
    """sim(X, Y) = (clip(sum(P * S), -1, 1) + 1) / 2 in [0, 1], batched over leading dims (App. B.2)."""
    plan, s = _plan_and_cosine(x, y, eps_ot, n_iter)
    score = jnp.sum(plan * s, axis=(-2, -1))
    return 0.5 * (jnp.clip(score, -1.0, 1.0) + 1.0)
