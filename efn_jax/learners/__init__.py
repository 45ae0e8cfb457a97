"""The registry of learners: ``config.method.learner`` -> its ``Learner`` (``efn_jax.learners.base``), one module
each. The training loop, the evaluation rollout and the run loaders ask it; none of them names a learner."""
from __future__ import annotations

from efn_jax.learners import efn, gcttt, r2a, resact
from efn_jax.learners.base import Learner

REGISTRY: dict[str, Learner] = {m.LEARNER.name: m.LEARNER for m in (efn, resact, r2a, gcttt)}
MAIN = efn.LEARNER.name  # the learner eval.py scores with the bank (the others are its baselines)
BASELINES = tuple(name for name in REGISTRY if name != MAIN)  # the learned baselines of App. B.4, in table order


def get(name: str) -> Learner:
    """The learner called ``name``; a ValueError naming the valid ones otherwise."""
    if name not in REGISTRY:
        raise ValueError(f"unknown learner {name!r}; valid: {', '.join(REGISTRY)}")
    return REGISTRY[name]


def of(config) -> Learner:
    """The learner ``config`` trains."""
    return get(config.method.learner)


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None):
    """c_t of the learner ``config`` trains (``Learner.context``): EFN's retrieved row, or a baseline's inputs."""
    return of(config).context(config, bank, tokens, latent_action, rows, prev_tokens, prev_action, take=take,
                              instruction=instruction, memory=memory, site=site)


def frozen(policy, config, params, bank):
    """The frozen controller of a policy trained by ``config``'s learner."""
    return of(config).frozen(policy, config, params, bank)

