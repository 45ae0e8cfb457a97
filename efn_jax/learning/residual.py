"""The residual Delta a and its squash (Sec. 3.3): the one place that decides how the actor's Gaussian becomes the
latent correction a0 + Delta a, how large it may be, and what it does to the executed control.

    u ~ N(mean, exp(log_std)^2),  y = tanh(u) in (-1, 1)^d            (the squashed unit residual)
    Delta a = scale * y                                                  (sampled: SAC's behaviour policy)
    Delta a = scale * tanh(mean)                                         (deterministic: evaluation)
    log pi(y) = sum [log N(u; mean, std) - log(1 - tanh^2 u)]            (in the unit range)

The log-probability, hence SAC's entropy and its target, is that of the unit residual y, never of Delta a: the
range ``scale`` is a constant of the policy, and folding log(scale) into log pi would shift the entropy by
dim * log(scale) nats, which the soft value then pays out every step: a living bonus that a successful, terminal
episode forfeits.

The copy path (``Copy``): where the actor reads a retrieved correction c-hat = a-hat - a0-hat, it enters the output
by a distance-weighted mix, Delta a = w c-hat + (1 - w) scale y with w = exp(-lambda d / d95) (REGENT's
interpolation), so the retrieved correction is the default and the network learns what is left. The mix is affine
in y with coefficients the policy does not control, so log pi(y) above stays the policy's log-probability.

``scale`` is in latent units, and a latent unit means different things to different decoders (the scripted codec maps
one latent unit to 1/4 control unit, a learned head can be several times more sensitive), so the config states the
residual's size in *control* units, ``network.residual_bound``, its one setting. ``derive_scale`` turns it into the
latent scale ``residual_bound / decoder_gain(policy)``, where the gain is the mean top singular value of the
decoder's per-token Jacobian over the offline bank's base actions (``decoder_gain``), and records it as
``network.residual_scale``; a saturated residual then moves the decoded control by about ``residual_bound`` whatever
the base policy. A policy whose head is a fixed linear codec states its gain instead (``control_gain``, the scripted
codec's 1/4: ``efn_jax.interface.BasePolicy``). With ``method.direct_action`` the actor's output is the whole latent
action, not a correction of a base action, and the bound is its latent range (gain 1). A config no run has measured
reads the bound at the suites' codec gain (``config.REFERENCE_GAIN``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax.config import REFERENCE_GAIN

_LOG2 = math.log(2.0)


class Copy(NamedTuple):
    """The copy path's inputs for one decision (leading batch dims allowed): the retrieved correction and its
    weight."""

    weight: jax.Array  # [...] w = exp(-lambda d / d95) in [0, 1]
    correction: jax.Array  # [..., T_a, D_a] c-hat = a-hat (executed) - a0-hat of the retrieved row, latent units


def scale(config) -> float:
    """The latent residual range: |Delta a| <= scale per latent entry. The one the run derived from its base
    policy's decoder (``network.residual_scale``), or where none was, the bound at ``REFERENCE_GAIN``."""
    derived = config.network.residual_scale
    return float(derived) if derived is not None else latent_range(config, REFERENCE_GAIN)


def latent_range(config, gain: float) -> float:
    """The latent range the residual bound comes to on a decoder that moves the control ``gain`` per latent unit:
    ``residual_bound / gain``; with ``method.direct_action`` the bound itself (the whole latent action, gain 1)."""
    bound = float(config.network.residual_bound)
    return bound if config.method.direct_action else bound / gain


def _gaussian_log_prob(u, mean, log_std):
    z = (u - mean) * jnp.exp(-log_std)
    return -0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi)


def _log_tanh_jacobian(u):
    """log |d tanh(u) / du| = log(1 - tanh^2 u), computed stably as 2 (log 2 - u - softplus(-2u))."""
    return 2.0 * (_LOG2 - u - jax.nn.softplus(-2.0 * u))


def _unit_log_prob(u, mean, log_std):
    """log pi(y) = sum_{T_a, D_a} [log N(u; mean, std) - log(1 - tanh^2 u)] for the unit residual y = tanh(u)."""
    per_dim = _gaussian_log_prob(u, mean, log_std) - _log_tanh_jacobian(u)
    return jnp.sum(per_dim, axis=(-2, -1))


def copy_weight(distance, d95: float, lam: float):
    """w = exp(-lam * d / d95): how much of the retrieved correction the copy path takes at retrieval distance
    ``d`` (1 - cos of the query's and the row's keys), ``d95`` the bank's 95th-percentile distance."""
    return jnp.exp(-lam * jnp.maximum(jnp.asarray(distance, jnp.float32), 0.0) / d95)


def copy_of(config, ctx) -> Copy | None:
    """The copy path's ``Copy`` of a context (``networks.Context``), None where ``method.copy_path`` is off."""
    if not config.method.copy_path:
        return None
    return Copy(ctx.copy_weight, ctx.ret_correction)


def mix(unit, scale_, copy: Copy | None = None):
    """Delta a from the unit residual ``unit`` (y or tanh(mean)): scale * y, or with the copy path
    w clip(c-hat) + (1 - w) scale y; always within [-scale, scale]."""
    scale_ = jnp.asarray(scale_, jnp.float32)
    own = jnp.clip(scale_ * unit, -scale_, scale_)
    if copy is None:
        return own
    w = jnp.asarray(copy.weight, jnp.float32)[..., None, None]
    copied = jnp.clip(jnp.asarray(copy.correction, jnp.float32), -scale_, scale_)
    return w * copied + (1.0 - w) * own


def sample(mean, log_std, rng, scale_, copy: Copy | None = None):
    """Reparameterised sample Delta a = mix(tanh(mean + std * eps)) and the log-probability of its unit residual.

    ``mean``/``log_std [..., T_a, D_a]`` -> ``(residual [..., T_a, D_a], log_prob [...])`` float32; ``scale`` a
    scalar or an array broadcasting against ``mean`` (the residual range)."""
    mean, log_std = mean.astype(jnp.float32), log_std.astype(jnp.float32)
    u = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, jnp.float32)
    return mix(jnp.tanh(u), scale_, copy), _unit_log_prob(u, mean, log_std)


def unit_of(residual, scale_, copy: Copy | None = None, eps: float = 1e-6):
    """The unit residual y that ``mix`` maps to ``residual`` (the inverse of the mix where w < 1), clipped to
    (-1 + eps, 1 - eps)."""
    scale_ = jnp.asarray(scale_, jnp.float32)
    residual = residual.astype(jnp.float32)
    if copy is not None:
        w = jnp.asarray(copy.weight, jnp.float32)[..., None, None]
        copied = jnp.clip(jnp.asarray(copy.correction, jnp.float32), -scale_, scale_)
        residual = (residual - w * copied) / jnp.maximum(1.0 - w, eps)
    return jnp.clip(residual / scale_, -1.0 + eps, 1.0 - eps)


def log_prob(mean, log_std, residual, scale_, copy: Copy | None = None, eps: float = 1e-6):
    """log pi of the unit residual that produced ``residual`` (``unit_of``) under the squashed Gaussian."""
    mean, log_std = mean.astype(jnp.float32), log_std.astype(jnp.float32)
    u = jnp.arctanh(unit_of(residual, scale_, copy, eps))
    return _unit_log_prob(u, mean, log_std)


def deterministic(mean, scale_, copy: Copy | None = None):
    """The evaluation residual mix(tanh(mean)) (the squashed mean), within [-scale, scale]."""
    return mix(jnp.tanh(mean.astype(jnp.float32)), scale_, copy)


def squash(config, distribution, rng, ctx=None):
    """(Delta a, log pi) from the actor's ``(mean, log_std)`` at context ``ctx`` under ``config``: a
    reparameterised sample, or for the w/o-SAC ablation (``method.deterministic``) the squashed mean with log pi = 0.
    ``ctx`` carries the copy path's inputs (``copy_of``; None: no copy path)."""
    mean, log_std = distribution
    copy = None if ctx is None else copy_of(config, ctx)
    if config.method.deterministic:
        return deterministic(mean, scale(config), copy), jnp.zeros(mean.shape[:-2], jnp.float32)
    return sample(mean, log_std, rng, scale(config), copy)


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


def derive_scale(config, decode, latents, gain: float | None = None):
    """(``config`` with ``network.residual_scale`` = ``latent_range(config, gain)``, the gain it used): ``gain`` the
    decoder's own where it is known (a linear codec's ``control_gain``), else ``decoder_gain(decode, latents)``;
    with ``method.direct_action`` the bound itself at gain 1. The derived scale is what the run's config records."""
    if config.method.direct_action:
        return config.replace(network=dict(residual_scale=latent_range(config, 1.0))), 1.0
    gain = decoder_gain(decode, latents) if gain is None else float(gain)
    if not np.isfinite(gain) or gain <= 0:
        raise ValueError(f"the decoder's Jacobian has gain {gain} at the base actions; it cannot turn "
                         "network.residual_bound (control units) into a latent range")
    return config.replace(network=dict(residual_scale=latent_range(config, gain))), gain


def control_size(decode, base_latent, residual):
    """|decode(a0 + Delta a) - decode(a0)|_inf per token: how far the residual moved the executed control,
    ``[..., T_a]`` (for checks and logs)."""
    moved = decode(base_latent + residual) - decode(base_latent)
    return jnp.max(jnp.abs(moved), axis=-1)
