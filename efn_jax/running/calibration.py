"""What a training run measures on its offline bank before it trains, and records in its config: the residual's
latent scale from its bound in control units (``network.residual_scale`` from ``network.residual_bound``, through
the base policy's decoder) and the copy path's distance scale d95 (``method.copy_d95``)."""
from __future__ import annotations

from typing import Callable

import numpy as np

from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.interface import EnvSpec
from efn_jax.learning import residual as residual_lib
from efn_jax.retrieval.retrieval import distance_percentile

DERIVE_ROWS = 1024  # the base actions the decoder's gain is measured at, at most


def derive_residual(config: EFNConfig, spec: EnvSpec, bank, log: Callable = print) -> EFNConfig:
    """``config`` with its latent residual scale derived from ``network.residual_bound`` and the base policy's
    decoder (``residual.derive_scale``): at the gain the policy states (``control_gain``), else at the decoder's
    Jacobian at the offline bank's base actions (at most ``DERIVE_ROWS`` of them); with ``method.direct_action``
    the bound itself. Logged."""
    if config.method.direct_action:
        derived, _ = residual_lib.derive_scale(config, None, None)
        log(f"residual: +-{derived.network.residual_scale:.4g} latent units, the whole latent action (direct_action)")
        return derived
    gain = getattr(spec.policy, "control_gain", None)
    latents = _base_actions(bank) if gain is None else None
    derived, gain = residual_lib.derive_scale(config, spec.policy.decode, latents, gain)
    log(f"residual: +-{config.network.residual_bound:g} control units = +-{derived.network.residual_scale:.4g} "
        f"latent units (the decoder moves the control {gain:.4g} per latent unit"
        + (" at the base actions)" if latents is not None else ", its codec's)"))
    return derived


def _base_actions(bank) -> np.ndarray:
    """The base actions of the bank's first ``DERIVE_ROWS`` steps, where the decoder's gain is measured."""
    rows = np.flatnonzero(np.asarray(bank.valid))[:DERIVE_ROWS]
    if len(rows) == 0:
        raise UsageError("the offline bank holds no step to measure the decoder's gain at, which turns "
                         "network.residual_bound (control units) into a latent range; collect a bank with steps "
                         "(bank.admission all, or more rollouts per task)")
    return np.asarray(bank.actions)[rows]


def derive_copy_distance(config: EFNConfig, bank, log: Callable = print) -> EFNConfig:
    """``config`` with the copy path's d95 measured on the training bank (``retrieval.distance_percentile``), logged;
    unchanged without the copy path or where the run's config already holds it."""
    if not config.method.copy_path or config.method.copy_d95 is not None:
        return config
    d95 = distance_percentile(bank, seed=config.train.seed)
    if d95 is None:
        raise UsageError("method.copy_path needs a training bank with two rollouts of one task to measure its "
                         "retrieval distances; set method.copy_d95 or method.copy_path=false")
    log(f"copy path: d95 = {d95:.4g} (the bank's 95th-percentile distance to another rollout's nearest step)")
    return config.replace(method=dict(copy_d95=d95))


def calibrate(config: EFNConfig, spec: EnvSpec, bank, log: Callable = print) -> EFNConfig:
    """``config`` as it trains on ``bank``: both measurements applied."""
    return derive_copy_distance(derive_residual(config, spec, bank, log), bank, log)
