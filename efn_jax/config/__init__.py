"""Frozen configuration dataclasses and the named presets ``smoke``, ``default``, ``fast``, ``paper`` and ``sites``.

Every knob of the method lives in this package: ``sections`` holds one frozen dataclass per part of the method and
``EFNConfig`` over them, ``parsing`` their text forms (``override`` for ``--set``, ``to_dict``/``from_dict`` for
the JSON written into checkpoints and exported policies), ``presets`` the named configs and what is applied on top
of one (a learner, an ablation). Configs are frozen and hashable, so they can be passed as static arguments to
``jax.jit``. The package imports none of the modules that read it: any of them may import it.
"""
from efn_jax.config.parsing import SECTIONS, from_dict, override, to_dict
from efn_jax.config.presets import (ABLATIONS, DIRECT_ACTION_SCALE, ENV_REWARD, EXPLORATION_STD, FAST_ACTOR_WARMUP,
                                    LEARNER_SETTINGS, PRESETS, RESIDUAL_CONTROL, SITE_ACTOR_WARMUP, SITE_DEMO_LEVELS,
                                    SITE_EXPLORATION_STD, SITE_LOG_STD_MAX, SITE_RESIDUAL_CONTROL, SITE_TEACHER_WEIGHT,
                                    ablate, default, demo_levels, fast, get_preset, paper, sites, sites_cpu, smoke, with_learner)
from efn_jax.config.sections import (ADMISSIONS, BANK_PLACEMENTS, BANK_SOURCES, CHOICES, EXACT_MATCH,
                                     EXPERIENCE_CONTEXTS, IMPLS, LEARNER_INPUTS, LEARNERS, PROPRIO_TOKENS,
                                     RETRIEVED_ACTIONS, REWARD_SOURCES, SELECTIONS, TASK_MATCHES, BankConfig,
                                     EFNConfig, GCTTTConfig, LearnerInputs, MethodConfig, NetworkConfig, R2AConfig,
                                     RetrievalConfig, RewardConfig, RewardNormConfig, SACConfig, Shapes,
                                     TrainConfig)

__all__ = [
    # sections
    "Shapes", "NetworkConfig", "SACConfig", "RetrievalConfig", "RewardConfig", "RewardNormConfig", "MethodConfig",
    "LearnerInputs", "R2AConfig", "GCTTTConfig", "BankConfig", "TrainConfig", "EFNConfig",
    "LEARNERS", "LEARNER_INPUTS", "REWARD_SOURCES", "EXPERIENCE_CONTEXTS", "RETRIEVED_ACTIONS", "PROPRIO_TOKENS",
    "TASK_MATCHES", "SELECTIONS", "EXACT_MATCH", "IMPLS", "ADMISSIONS", "BANK_SOURCES", "BANK_PLACEMENTS",
    "CHOICES",
    # text forms
    "SECTIONS", "override", "to_dict", "from_dict",
    # presets
    "smoke", "default", "paper", "fast", "sites", "sites_cpu", "PRESETS", "get_preset", "LEARNER_SETTINGS", "ABLATIONS",
    "with_learner", "ablate", "demo_levels", "ENV_REWARD", "RESIDUAL_CONTROL", "EXPLORATION_STD", "FAST_ACTOR_WARMUP",
    "SITE_RESIDUAL_CONTROL", "SITE_EXPLORATION_STD", "SITE_TEACHER_WEIGHT", "SITE_DEMO_LEVELS", "SITE_ACTOR_WARMUP", "SITE_LOG_STD_MAX",
    "DIRECT_ACTION_SCALE",
]
