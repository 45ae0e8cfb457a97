"""The registry of learners: ``config.method.learner`` -> its ``Learner`` (``efn_jax.learners.base``), one module
each. The trainer, the evaluation rollout, the report and the run loaders ask it; none of them names a learner.

Adding a learner is one module holding its ``Learner`` (its declaration: ``efn_jax.config.learners``) and one
line: in ``SHIPPED`` below (with its declaration in ``efn_jax.config.learners.BUILTIN``), or, outside efn-jax, an
entry point of the group ``efn_jax.learners`` naming it (``efn_jax.config.learners.plugins``).
"""
from __future__ import annotations

from efn_jax.config import learners as declarations
from efn_jax.learners import efn, gcttt, r2a, resact
from efn_jax.learners.base import Learner

SHIPPED: dict[str, Learner] = {m.LEARNER.name: m.LEARNER for m in (efn, resact, r2a, gcttt)}
MAIN = declarations.MAIN  # the learner eval.py scores with the bank at every cap (the others are its baselines)
# eval.json's key of the trained policy's row, whichever learner trained it (it was always the main learner's name)
TRAINED = MAIN


def registry() -> dict[str, Learner]:
    """Every learner: the shipped ones, then those of entry points (loaded on the first call)."""
    return {**SHIPPED, **{learner.name: learner for learner in declarations.plugins()}}


def names() -> tuple[str, ...]:
    return tuple(registry())


def get(name: str) -> Learner:
    """The learner called ``name``; a ValueError naming the valid ones otherwise."""
    return declarations.named(name, SHIPPED, registry)


def find(method: str) -> Learner | None:
    """The learner an evaluation method is, or None for a method that is no learner (the base policy, kNN-RAG)."""
    return registry().get(method)


def of(config) -> Learner:
    """The learner ``config`` trains."""
    return get(config.method.learner)


def baselines() -> tuple[str, ...]:
    """The learners scored beside the main one from their own checkpoints (App. B.4's baselines), in table order."""
    return tuple(name for name, learner in registry().items() if not learner.declaration.main)


def table_order() -> tuple[str, ...]:
    """Every learner in the order of Table 1's rows: the baselines, then the main learner."""
    return baselines() + (MAIN,)


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None):
    """c_t of the learner ``config`` trains (``Learner.context``): EFN's retrieved row, or a baseline's inputs."""
    return of(config).context(config, bank, tokens, latent_action, rows, prev_tokens, prev_action, take=take,
                              instruction=instruction, memory=memory, site=site)


def frozen(policy, config, params, bank):
    """The frozen controller of a policy trained by ``config``'s learner."""
    return of(config).frozen(policy, config, params, bank)


def __getattr__(name):
    """``REGISTRY`` and ``BASELINES``: ``registry()`` and ``baselines()``, entry points included."""
    if name == "REGISTRY":
        return registry()
    if name == "BASELINES":
        return baselines()
    raise AttributeError(f"module 'efn_jax.learners' has no attribute {name!r}")
