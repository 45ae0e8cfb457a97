"""The residual Delta a and its squash (Sec. 3.3): the one place that decides how the actor's Gaussian becomes the
latent correction a0 + Delta a, how large it may be, and what it does to the executed control.

    u ~ N(mean, exp(log_std)^2),  Delta a = scale * tanh(u)         (sampled, SAC's behaviour policy)
    Delta a = scale * tanh(mean)                                     (deterministic, evaluation)
    log pi(Delta a) = sum [log N(u; mean, std) - log |d(scale tanh u)/du|]

``scale`` is ``network.residual_scale``, in latent units. A latent unit means different things to different
decoders (the scripted codec maps one latent unit to 1/4 control unit, a learned head can be several times more
sensitive), so ``network.residual_control`` states the bound in *control* units instead: ``derive_scale`` sets the
latent scale to ``residual_control / decoder_gain(policy)``, where the gain is the mean top singular value of the
decoder's per-token Jacobian over the offline bank's base actions (``decoder_gain``). A saturated residual then
moves the decoded control by about ``residual_control`` whatever the base policy.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_LOG2 = math.log(2.0)


def scale(config) -> float:
    """The latent residual range: |Delta a| <= scale per latent entry."""
    return float(config.network.residual_scale)


def _gaussian_log_prob(u, mean, log_std):
    z = (u - mean) * jnp.exp(-log_std)
    return -0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi)


def _log_tanh_jacobian(u, scale_):
    """log |d(scale tanh u)/du| = log scale + log(1 - tanh^2 u), computed stably as
    log(1 - tanh^2 u) = 2 (log 2 - u - softplus(-2u))."""
    return jnp.log(scale_) + 2.0 * (_LOG2 - u - jax.nn.softplus(-2.0 * u))


def _squashed_log_prob(u, mean, log_std, scale_):
    """log pi(Delta a) = sum_{T_a, D_a} [log N(u; mean, std) - log|J|] for Delta a = scale * tanh(u)."""
    per_dim = _gaussian_log_prob(u, mean, log_std) - _log_tanh_jacobian(u, scale_)
    return jnp.sum(per_dim, axis=(-2, -1))


def sample(mean, log_std, rng, scale_):
    """Reparameterised sample Delta a = scale * tanh(mean + std * eps) and its log-probability.

    ``mean``/``log_std [..., T_a, D_a]`` -> ``(residual [..., T_a, D_a], log_prob [...])`` float32; ``scale`` a
    scalar or an array broadcasting against ``mean`` (the residual range)."""
    mean, log_std = mean.astype(jnp.float32), log_std.astype(jnp.float32)
    scale_ = jnp.asarray(scale_, jnp.float32)
    u = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, jnp.float32)
    residual = jnp.clip(scale_ * jnp.tanh(u), -scale_, scale_)
    return residual, _squashed_log_prob(u, mean, log_std, scale_)


def log_prob(mean, log_std, residual, scale_, eps: float = 1e-6):
    """log pi(residual) under the squashed Gaussian; the residual is clipped to (1 - eps) * scale before atanh."""
    mean, log_std = mean.astype(jnp.float32), log_std.astype(jnp.float32)
    scale_ = jnp.asarray(scale_, jnp.float32)
    u = jnp.arctanh(jnp.clip(residual.astype(jnp.float32) / scale_, -1.0 + eps, 1.0 - eps))
    return _squashed_log_prob(u, mean, log_std, scale_)


def deterministic(mean, scale_):
    """The evaluation residual scale * tanh(mean) (the squashed mean), clipped to [-scale, scale]."""
    scale_ = jnp.asarray(scale_, jnp.float32)
    return jnp.clip(scale_ * jnp.tanh(mean.astype(jnp.float32)), -scale_, scale_)


def squash(config, distribution, rng):
    """(Delta a, log pi) from the actor's ``(mean, log_std)`` under ``config``: a reparameterised sample, or for the
    w/o-SAC ablation (``method.deterministic``) the squashed mean with log pi = 0."""
    mean, log_std = distribution
    if config.method.deterministic:
        return deterministic(mean, scale(config)), jnp.zeros(mean.shape[:-2], jnp.float32)
    return sample(mean, log_std, rng, scale(config))


# ----------------------------------------------------------------------------- the range in control units

def decoder_gain(decode, latents) -> float:
    """How far the decoded control moves per latent unit: the mean over ``latents [N, T_a, D_a]`` (base actions)
    and their tokens of the top singular value of d decode(a)_t / d a_t (the per-token Jacobian). 0.25 for the
    scripted codec (gain 4); a learned head's is measured where its base actions lie."""
    latents = jnp.asarray(latents, jnp.float32)
    jac = jax.vmap(jax.jacfwd(decode))(latents)  # [N, T_a, ctrl, T_a, D_a]
    t = latents.shape[1]
    per_token = jnp.stack([jac[:, i, :, i, :] for i in range(t)], axis=1)  # [N, T_a, ctrl, D_a]
    top = jnp.linalg.svd(per_token, compute_uv=False)[..., 0]
    return float(jnp.mean(top))


def derive_scale(config, decode, latents):
    """``config`` with ``network.residual_scale`` = ``network.residual_control / decoder_gain`` (unchanged when
    ``residual_control`` is None), and the gain it used. The derived scale is what the run's config records."""
    control = config.network.residual_control
    if control is None:
        return config, None
    gain = decoder_gain(decode, latents)
    if not np.isfinite(gain) or gain <= 0:
        raise ValueError(f"the decoder's Jacobian has gain {gain} at the base actions; it cannot bound a residual "
                         "in control units (set network.residual_control=none and network.residual_scale)")
    return config.replace(network=dict(residual_scale=float(control / gain))), gain


def control_size(decode, base_latent, residual):
    """|decode(a0 + Delta a) - decode(a0)|_inf per token: how far the residual moved the executed control,
    ``[..., T_a]`` (for checks and logs)."""
    moved = decode(base_latent + residual) - decode(base_latent)
    return jnp.max(jnp.abs(moved), axis=-1)
