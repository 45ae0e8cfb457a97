"""Frozen configuration dataclasses and the named presets ``smoke``, ``default``, ``fast``, ``paper``, ``sites`` and
``sites_cpu``.

Every knob of the method lives in this package: ``sections`` holds one frozen dataclass per part of the method and
``EFNConfig`` over them, ``learners`` what the config knows of each learner (its declaration: inputs, ``--method``
settings, table label; the learner registry's config), ``parsing`` their text forms (``override`` for ``--set``,
``to_dict``/``from_dict`` for the JSON written into checkpoints and exported policies), ``presets`` the named configs
and what is applied on top of one (an ablation). Configs are frozen and hashable, so they can be passed as static
arguments to ``jax.jit``. The package imports none of the modules that read it: any of them may import it.
"""
from efn_jax.config.learners import (ENV_REWARD, LEARNER_SETTINGS, LEARNERS, MAIN, NO_RETRIEVAL, Declaration,
                                     GCTTTConfig, LearnerInputs, R2AConfig, declaration, names, with_learner)
from efn_jax.config.parsing import SECTIONS, from_dict, override, to_dict
from efn_jax.config.presets import (ABLATIONS, DIRECT_ACTION_SCALE, EXPLORATION_STD, FAST_ACTOR_WARMUP, PRESETS,
                                    RESIDUAL_CONTROL, SITE_ACTOR_WARMUP, SITE_DEMO_LEVELS, SITE_EXPLORATION_STD,
                                    SITE_LOG_STD_MAX, SITE_RANGE_START, SITE_RANGE_STEPS, SITE_RESIDUAL_CONTROL,
                                    SITE_TEACHER_WEIGHT, ablate, default, demo_levels, fast, get_preset, paper, sites,
                                    sites_cpu, smoke)
from efn_jax.config.sections import (ADMISSIONS, BANK_PLACEMENTS, BANK_SOURCES, CHOICES, DERIVED, EXACT_MATCH,
                                     EXPERIENCE_CONTEXTS, IMPLS, PROPRIO_TOKENS, REFERENCE_GAIN, RETRIEVED_ACTIONS,
                                     REWARD_SOURCES, SELECTIONS, TASK_MATCHES, BankConfig, EFNConfig, MethodConfig,
                                     NetworkConfig, RetrievalConfig, RewardConfig, RewardNormConfig, SACConfig, Shapes,
                                     TrainConfig)

__all__ = [
    # sections
    "Shapes", "NetworkConfig", "SACConfig", "RetrievalConfig", "RewardConfig", "RewardNormConfig", "MethodConfig",
    "LearnerInputs", "R2AConfig", "GCTTTConfig", "BankConfig", "TrainConfig", "EFNConfig",
    "REWARD_SOURCES", "EXPERIENCE_CONTEXTS", "RETRIEVED_ACTIONS", "PROPRIO_TOKENS",
    "TASK_MATCHES", "SELECTIONS", "EXACT_MATCH", "IMPLS", "ADMISSIONS", "BANK_SOURCES", "BANK_PLACEMENTS",
    "CHOICES", "DERIVED", "REFERENCE_GAIN",
    # learners
    "Declaration", "LEARNERS", "LEARNER_SETTINGS", "MAIN", "NO_RETRIEVAL", "ENV_REWARD", "declaration", "names",
    "with_learner",
    # text forms
    "SECTIONS", "override", "to_dict", "from_dict",
    # presets
    "smoke", "default", "paper", "fast", "sites", "sites_cpu", "PRESETS", "get_preset", "ABLATIONS",
    "ablate", "demo_levels", "RESIDUAL_CONTROL", "EXPLORATION_STD", "FAST_ACTOR_WARMUP",
    "SITE_RESIDUAL_CONTROL", "SITE_EXPLORATION_STD", "SITE_TEACHER_WEIGHT", "SITE_DEMO_LEVELS", "SITE_ACTOR_WARMUP",
    "SITE_RANGE_START", "SITE_RANGE_STEPS", "SITE_LOG_STD_MAX",
    "DIRECT_ACTION_SCALE",
]
