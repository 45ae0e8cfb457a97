"""efn-jax: Experience Feedback Networks (Dejavu, CVPR 2026) in JAX.

The library is built in layers, bottom up (``LAYERS``); a module imports only from its own layer and the layers
below it:

    base        errors, interface (the base policy and env spec a user implements), metrics, config/
    memory      the experience bank: mean-max keys, the bank, its disk format, episodes, demonstrations, growth,
                the offline bank's plan
    retrieval   top-k, tiles, Pallas kernels, Sinkhorn similarity, retrieval from the bank (Sec. 3.2, 3.4)
    learning    the networks, the residual, the shaped reward, replay, SAC, ``act``, frozen controllers, sharding
    learners    one module per learner (EFN and the baselines of App. B.4) and their registry
    running     a training run as a pipeline of stages (the run directory and resume, the offline bank, memory
                checks, calibration, the trainer and its loop, logs, Ctrl-C, the final evaluation and the export),
                the trainer, data parallelism, checkpoints, the command lines' shared flags
    evaluation  the frozen evaluation: the compiled rollout and its waves, the pipeline, dependence, Table 1

The core math, ``act`` and ``make_act_fn`` are importable from here directly; ``export_policy`` and ``load_policy`` are
loaded on first use (they pull in orbax). A module's name from before the layers (``efn_jax.experiment``,
``efn_jax.bank``, ...) still resolves to that module in its layer (``MOVED``).
"""
from efn_jax import config
from efn_jax.config import EFNConfig, RetrievalConfig, RewardConfig, get_preset
from efn_jax.learning.act import act, make_act_fn
from efn_jax.learning.reward import RewardTerms, shaped_reward
from efn_jax.memory import bank
from efn_jax.memory.bank import ExperienceBank
from efn_jax.memory.keys import mean_max_key, token_cosine_matrix
from efn_jax.retrieval.retrieval import Retrieved, retrieve
from efn_jax.retrieval.similarity import sinkhorn_plan, sinkhorn_similarity

LAYERS = ("base", "memory", "retrieval", "learning", "learners", "running", "evaluation")
BASE = ("config", "errors", "interface", "metrics")  # the modules of the base layer, directly under efn_jax

_LAZY = {
    "export_policy": ("efn_jax.running.checkpoint", "export_policy"),
    "load_policy": ("efn_jax.running.checkpoint", "load_policy"),
}
# Each module's name before the layers -> where it lives now (the names of layers themselves excepted)
MOVED = {
    **{name: f"efn_jax.memory.{name}" for name in ("keys", "bank_io", "collect", "demos", "growth")},
    **{name: f"efn_jax.retrieval.{name}" for name in ("topk", "tiles", "kernels", "similarity")},
    **{name: f"efn_jax.learning.{name}" for name in ("networks", "residual", "reward", "replay", "sac",
                                                      "controllers", "sharding")},
    **{name: f"efn_jax.running.{name}" for name in ("parallel", "train_loop", "chunks", "experiment", "rundir",
                                                     "offline", "checkpoint", "runs", "interrupts", "atomic",
                                                     "cli")},
    **{name: f"efn_jax.evaluation.{name}" for name in ("evaluator", "dependence", "report", "plots")},
    "training": "efn_jax.running.trainer",
}

__all__ = [
    "ExperienceBank", "EFNConfig", "RetrievalConfig", "Retrieved", "RewardConfig", "RewardTerms", "bank",
    "config", "get_preset", "mean_max_key", "retrieve", "shaped_reward", "sinkhorn_plan",
    "sinkhorn_similarity", "token_cosine_matrix", "act", "make_act_fn", *_LAZY,
]


def __getattr__(name):
    import importlib

    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    if name in MOVED:
        return importlib.import_module(MOVED[name])
    raise AttributeError(f"module 'efn_jax' has no attribute {name!r}")
