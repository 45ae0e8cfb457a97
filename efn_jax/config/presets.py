"""The named presets ``smoke``, ``default``, ``fast``, ``paper``, ``sites`` and ``sites_cpu``, and the settings applied
on top of one: a removed part (``ablate``, ``ABLATIONS``) and the site demonstrations' bank sizes (``demo_levels``); a
learner's are its declaration's (``efn_jax.config.learners.with_learner``)."""
from __future__ import annotations

import dataclasses
import math

from efn_jax.config.learners import ENV_REWARD
from efn_jax.config.sections import (BankConfig, EFNConfig, GCTTTConfig, MethodConfig, NetworkConfig, R2AConfig,
                                     RetrievalConfig, RewardConfig, SACConfig, Shapes, TrainConfig)


def smoke() -> EFNConfig:
    """Tiny shapes and budgets for CPU tests."""
    return EFNConfig(
        name="smoke",
        # a mean head near zero rather than at it, so that the CPU tests' residual equations see a residual
        network=NetworkConfig(width=32, num_heads=2, encoder_layers=1, head_hidden=32, mean_init_scale=1e-3),
        retrieval=RetrievalConfig(k=4, top_n_rollouts=8),
        sac=SACConfig(batch_size=32, updates_per_step=1, replay_capacity=4_096),
        bank=BankConfig(rollouts_per_task=2),
        train=TrainConfig(num_envs=8, total_steps=8 * 2 * 5, steps_per_epoch=5, eval_episodes=16,
                          checkpoint_every=1),
        r2a=R2AConfig(neighbours=4, key_dim=16, hidden=32),
        gcttt=GCTTTConfig(top_m=32, steps=2, replay_rollouts_per_task=2),
    )


# The residual a policy on the shipped suites may add, in control units (the config's default: the scripted
# codec's +-0.5 latent), and the exploration it starts with and settles at: a pre-tanh std of 0.38, relative to the
# range (the paper's entropy target -0.25 per dimension at the scripted codec's range). With both relative to the
# decoder, a learned base policy's more sensitive head gets the same start as the scripted one
# (efn_jax.learning.residual).
RESIDUAL_CONTROL = NetworkConfig.residual_bound
EXPLORATION_STD = 0.38


def _bounded(network: NetworkConfig = NetworkConfig(), control: float = RESIDUAL_CONTROL,
             std: float = EXPLORATION_STD) -> NetworkConfig:
    """``network`` with its residual bounded by ``control`` (control units) and its initial exploration std
    ``std``."""
    return dataclasses.replace(network, residual_bound=control, residual_scale=None, init_log_std=math.log(std))


def default() -> EFNConfig:
    """Small shapes for the shipped MJX suites: 256 envs train fast on one GPU. The residual is bounded in control
    units and explores with a fixed fraction of its range (``RESIDUAL_CONTROL``, ``EXPLORATION_STD``)."""
    return EFNConfig(name="default", network=_bounded(), sac=SACConfig(target_std=EXPLORATION_STD))


def paper() -> EFNConfig:
    """The paper's shapes (tokens 256x4096, latent action 4x4096, width 1024, 2 encoder layers) and its SAC
    schedule (batch 32, one update per env step). Its residual keeps the config's bound in control units
    (``RESIDUAL_CONTROL``), which a run turns into a latent range through its base policy's decoder: +-0.5 per
    latent entry on a decoder of the suites' gain (``REFERENCE_GAIN``)."""
    return EFNConfig(
        name="paper",
        shapes=Shapes(num_tokens=256, token_dim=4096, action_tokens=4, action_dim=4096, instruction_dim=4096),
        network=NetworkConfig(width=1024, num_heads=8, encoder_layers=2, head_hidden=1024, dropout=0.1,
                              dtype="bfloat16"),
        sac=SACConfig(batch_size=32, updates_per_step=1),
        train=TrainConfig(num_envs=1),
    )


def fast() -> EFNConfig:
    """``default`` with SAC settings for short runs at ~1024 envs on one GPU: 32 gradient steps of batch 512 per
    actor step, a success bonus of 5 (normalised reward units) on successful episode ends, Polyak tau 0.02 (App.
    B.2: 0.005), Adam 1e-3 for actor and critic (App. B.2: 3e-4) and initial alpha 0.01: the paper's values need
    more gradient steps than a short run has to move the policy off the base (the runs under both:
    bench/results/learning/README.md). The critic normalises its layers and learns the task's value without the
    entropy term (``sac.backup_entropy``): with the soft value its loss and Q drifted on the learned base policy
    (bench/results/README.md, "The learned (BC) base on the CPU: critic loss and Q")."""
    return EFNConfig(name="fast", network=dataclasses.replace(_bounded(), critic_layer_norm=True),
                     sac=SACConfig(batch_size=512, updates_per_step=32, tau=0.02, actor_lr=1e-3, critic_lr=1e-3,
                                   init_alpha=0.01, target_std=EXPLORATION_STD, actor_warmup=FAST_ACTOR_WARMUP,
                                   backup_entropy=False),
                     method=MethodConfig(success_bonus=5.0))


FAST_ACTOR_WARMUP = 1024  # fast's critic-only gradient steps: 32 of its actor steps, about two thirds of one epoch


SITE_RESIDUAL_CONTROL = 1.0  # control units: a site's camera shift needs the whole grasp and the grip (envs/README)
SITE_EXPLORATION_STD = 0.05
# The teacher's weight beside SAC's actor loss at sites, and the demonstrations per task the training sites hold:
# every training site holds some, so that every decision retrieves a row of its own site (a site without any teaches
# the actor to act on the current frame alone) and the bank's size varies as a deployed bank's does
SITE_TEACHER_WEIGHT = 10.0
SITE_DEMO_LEVELS = (2, 4, 8)
SITE_ACTOR_WARMUP = 2048
# The executed residual's range widens from a quarter to the whole over training (``sac.range_start``,
# ``range_steps``): a correction the actor has half learned acts as a bounded step in the teacher's direction.
# ``sites`` widens it over about the env steps a 3-minute run of 1024 envs takes; ``sites_cpu`` over its whole run
SITE_RANGE_START = 0.25
SITE_RANGE_STEPS = 500_000
# The exploration std may reach twice its target and no more: the temperature's pull for entropy moves the log std
# by the optimizer's step however small alpha becomes, so the std rises to whatever bound it has; at a quarter of
# the range the executed noise outweighs the correction the actor has learned, and at the target itself the
# entropy target is out of reach and alpha grows until it shrinks the mean (bench/results/site_learning/README.md)
SITE_LOG_STD_MAX = math.log(2 * SITE_EXPLORATION_STD)


def sites() -> EFNConfig:
    """``fast`` for deployment sites (envs' ``sites`` option), where only a site's experience tells the residual
    what the current frame cannot (README "Deployment sites"). The training bank holds the spec's site
    demonstrations, 2 to 8 per task depending on the site (``BankConfig.demo_levels``; ``bank.grow`` adds the
    actor's own successes); retrieval keeps to the episode's site and exact task and takes the best row in training
    as at evaluation; the networks read the retrieved transition (F_hat, a_hat, F_hat+) and l, a_hat as executed
    there (the "correction" context, which adds a_hat - a0_hat and F_hat - F_t, did worse on the CPU site toy:
    bench/results/README.md "Site demonstrations"). The residual may move the control by a
    whole unit (a corrected grasp needs it: with the fixed scene's 1/8 even a privileged correction stays at the
    base policy's success, bench/results/README.md "Site demonstrations"), exploring with a twentieth of that range.
    With that much authority the dense reward of Eq. 13 can be raised without succeeding (its motion term pays for
    moving, [p]_+ for returning after moving away; the run: bench/results/README.md "Site demonstrations"), so the
    residual learns from the env's success, as the baselines do, and the retrieved experience enters through the
    networks' inputs. Beside SAC the actor's squashed mean is distilled toward the site demonstrator's correction at
    the actor's own states (``sac.teacher_weight``): a sparse success says nothing about which retrieved row carries a
    site's correction, and at a held-out site, where there is no teacher, only that site's retrieved experience can
    stand in for it. The executed residual's range widens from a quarter to the whole over training."""
    config = fast()
    network = _bounded(config.network, SITE_RESIDUAL_CONTROL, SITE_EXPLORATION_STD)
    return dataclasses.replace(
        config, name="sites", bank=BankConfig(source="demos", demo_levels=SITE_DEMO_LEVELS), reward=RewardConfig(),
        network=dataclasses.replace(network, log_std_max=SITE_LOG_STD_MAX, critic_layer_norm=True),
        sac=dataclasses.replace(config.sac, target_std=SITE_EXPLORATION_STD, teacher_weight=SITE_TEACHER_WEIGHT,
                                actor_warmup=SITE_ACTOR_WARMUP, backup_entropy=False, range_start=SITE_RANGE_START,
                                range_steps=SITE_RANGE_STEPS),
        retrieval=dataclasses.replace(config.retrieval, task_match="exact", selection="argmax"),
        method=dataclasses.replace(config.method, experience_context="transition", retrieved_action="executed",
                                   **ENV_REWARD))


def sites_cpu() -> EFNConfig:
    """``sites`` at a size a 2-core CPU trains in minutes, for checking a change to the site learner on the real MJX
    path before it goes to a GPU (``bench/site_learning.py``, ``tests/test_site_learner.py``): width 32, one encoder
    layer, 64 envs, batch 256 with 16 updates per actor step, 512 critic-only steps, ten epochs of one 50-step
    horizon."""
    config = sites()
    return dataclasses.replace(
        config, name="sites_cpu", network=dataclasses.replace(config.network, width=32, encoder_layers=1),
        sac=dataclasses.replace(config.sac, batch_size=256, updates_per_step=16, actor_warmup=512,
                                range_steps=64 * 50 * 10),
        train=dataclasses.replace(config.train, num_envs=64, steps_per_epoch=50, total_steps=64 * 50 * 10,
                                  eval_episodes=0, checkpoint_every=1000))


# ----------------------------------------------------------------------------------------------- ablations
# The direct-action ablation's bound: with no base action the actor's output is the whole latent action, so its bound
# is that action's range, in latent units (gain 1): the largest latent entry of any control in [-1, 1]^4 under the
# suites' codec (gain 4)
DIRECT_ACTION_SCALE = 4.5

# The paper's ablation table (App. C.1, Table "Ablation studies"; Sec. 4.3), one row per removed part, and the
# ``fast`` preset's own addition. w/o SAC: the paper replaces SAC by "a value-style critic without the
# entropy-regularized actor update"; here the actor stays and is deterministic (DDPG-style: it ascends min Q, with no
# entropy term and no temperature, exploring with Gaussian noise of 0.1 x the residual range): a critic-only
# controller would need the critic at deployment, and the exported policy holds the actor alone. w/o anti-idle drops
# the anti-idling penalty (w_lazy); the motion term m_t, which Eq. 13 keeps "to avoid degenerate idling", stays.
# Direct action: the actor's output is the whole latent action, within +-DIRECT_ACTION_SCALE so that it can express
# every control (App. C.3: "the same lightweight MLP head").
ABLATIONS = {
    "no_sac": dict(method=dict(deterministic=True)),
    "no_dense": dict(method=dict(ENV_REWARD)),
    "no_instruction": dict(retrieval=dict(use_instruction_filter=False)),
    "no_efficiency": dict(retrieval=dict(use_efficiency_prior=False)),
    "no_anti_idle": dict(reward=dict(w_lazy=0.0)),
    "direct_action": dict(method=dict(direct_action=True),
                          network=dict(residual_bound=DIRECT_ACTION_SCALE)),
    "no_success_bonus": dict(method=dict(success_bonus=0.0)),
}


def demo_levels(most: int) -> tuple[int, ...]:
    """The demonstrations per task the training sites hold for ``train.py --site_demos N``: 0, the powers of two
    below N, and N (16: 0, 1, 2, 4, 8, 16)."""
    if most < 0:
        raise ValueError(f"site demonstrations must be >= 0, got {most}")
    return tuple(sorted({0, most} | {2 ** k for k in range(most.bit_length()) if 2 ** k < most}))


def ablate(config: EFNConfig, name: str) -> EFNConfig:
    """``config`` with the part ``name`` of ``ABLATIONS`` removed (fields of other sections kept)."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; choose one of {', '.join(ABLATIONS)}")
    return config.replace(**ABLATIONS[name])


PRESETS = {"smoke": smoke, "default": default, "paper": paper, "fast": fast, "sites": sites, "sites_cpu": sites_cpu}


def get_preset(name: str) -> EFNConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
