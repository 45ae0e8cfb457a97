"""Retrieval keys by mean-max fusion (paper Eq. 1-2), the entity-order key, and the token cosine matrix (App. B.2)."""
from __future__ import annotations

import jax.numpy as jnp


def _normalize(x, eps, axis=-1):
    return x / (jnp.linalg.norm(x, axis=axis, keepdims=True) + eps)


def mean_max_key(features, eps: float = 1e-6):
    """Eq. 1-2: l2-normalise each token over channels, mean- and max-pool over tokens, normalise each,
    average the two and normalise again. ``[..., L, C] -> [..., C]`` float32, unit norm."""
    tokens = _normalize(jnp.asarray(features, jnp.float32), eps)
    mean = _normalize(jnp.mean(tokens, axis=-2), eps)
    peak = _normalize(jnp.max(tokens, axis=-2), eps)
    return _normalize(0.5 * mean + 0.5 * peak, eps)


def entity_key(features, eps: float = 1e-6):
    """The tokens in entity order as one unit key: each token l2-normalised over channels, all concatenated and
    normalised again. Unlike the mean-max key, which pools over tokens, it keeps which entity is where (a comparison
    key for ``bench/probes``). ``[..., L, C] -> [..., L * C]`` float32, unit norm."""
    tokens = _normalize(jnp.asarray(features, jnp.float32), eps)
    return _normalize(tokens.reshape(tokens.shape[:-2] + (-1,)), eps)


def token_cosine_matrix(x, y, eps: float = 1e-6):
    """S = norm(X) norm(Y)^T: ``[..., L1, C], [..., L2, C] -> [..., L1, L2]`` float32 in [-1, 1]."""
    xn = _normalize(jnp.asarray(x, jnp.float32), eps)
    yn = _normalize(jnp.asarray(y, jnp.float32), eps)
    return jnp.einsum("...ic,...jc->...ij", xn, yn)
