"""efn-jax: Experience Feedback Networks (Dejavu, CVPR 2026) in JAX.

The core math and ``act`` are importable from here directly; ``export_policy`` and ``load_policy`` are
loaded on first use (they pull in orbax). ``act`` is imported eagerly: the submodule ``efn_jax.act`` has the
same name, and an import of the submodule must not shadow the function.
"""
from efn_jax import bank, config
from efn_jax.act import act
from efn_jax.bank import ExperienceBank
from efn_jax.config import EFNConfig, RetrievalConfig, RewardConfig, get_preset
from efn_jax.keys import mean_max_key, token_cosine_matrix
from efn_jax.retrieval import Retrieved, retrieve
from efn_jax.reward import RewardTerms, shaped_reward
from efn_jax.similarity import sinkhorn_plan, sinkhorn_similarity

_LAZY = {
    "export_policy": ("efn_jax.checkpoint", "export_policy"),
    "load_policy": ("efn_jax.checkpoint", "load_policy"),
}

__all__ = [
    "ExperienceBank", "EFNConfig", "RetrievalConfig", "Retrieved", "RewardConfig", "RewardTerms", "bank",
    "config", "get_preset", "mean_max_key", "retrieve", "shaped_reward", "sinkhorn_plan",
    "sinkhorn_similarity", "token_cosine_matrix", "act", *_LAZY,
]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'efn_jax' has no attribute {name!r}")
