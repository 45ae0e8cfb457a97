"""What the config knows of each learner: the learner registry's config.

A learner's ``Declaration`` holds its facts that a config needs without any JAX code: its name
(``config.method.learner``), the inputs its networks read (``LearnerInputs``), the settings ``train.py --method``
applies on top of a preset, its row label in Table 1, and whether its frozen policy retrieves from the bank and
grows it. The learner's code lives in its module of ``efn_jax.learners``, whose ``Learner`` record carries this
declaration. The config sections of the learners that have their own (``R2AConfig``, ``GCTTTConfig``) are here too.

The learners efn-jax ships are ``BUILTIN``. A learner defined outside the package is one module whose ``Learner``
(``efn_jax.learners.base``) an entry point of the group ``ENTRY_POINTS`` names, e.g. in its package's
pyproject.toml::

    [project.entry-points."efn_jax.learners"]
    plain = "my_package.plain_learner:LEARNER"

Such modules are loaded on first need (``plugins``), never while the config is imported, so the config imports
nothing above itself.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

from efn_jax.errors import check_fields

ENTRY_POINTS = "efn_jax.learners"
ENV_REWARD = dict(reward_source="env", success_bonus=0.0)  # the env's success alone (a bonus applies to Eq. 13 only)


@dataclasses.dataclass(frozen=True)
class LearnerInputs:
    """What a learner's actor and critics read besides the current frame F_t and the base action a0_t. The networks
    and the training loop size and fill their inputs from these traits; the learner's module (``efn_jax.learners``)
    builds the context itself. Here, below the networks, so that they need not import the learners."""

    retrieval: bool  # a bank row that EFN's retrieval returned (F_hat, a_hat and, per experience_context, more)
    row_slots: bool  # the (F_hat, a_hat) token and action slots, filled by the retrieved row or ResAct's inputs
    state: bool  # App. B.4's state parts: the instruction embedding e(l) and the proprioception f_prop
    prev_frame: bool  # the previous frame F_{t-1} and executed action a_{t-1}, carried from step to step
    bank_memory: bool  # the bank's rows as memory, for a network part of the learner's own (R2A's u_t)
    reads: str  # the inputs in words, for messages that refuse the policy where other inputs are needed


@dataclasses.dataclass(frozen=True)
class Declaration:
    """One learner as the config and the tables know it (its code: ``efn_jax.learners``)."""

    name: str  # config.method.learner and train.py's --method
    inputs: LearnerInputs
    label: str  # its row in Table 1 ("+ResAct"; the main learner's rows add the bank's cap)
    style: str  # how a message names its policy ("ResAct-style")
    train_flag: str  # the train.py flags that train it
    method: dict = dataclasses.field(default_factory=dict)  # the method fields --method sets beside ``learner``
    retrieves: bool = False  # every decision of its frozen policy reads one row that retrieval returned
    grows: bool = False  # its evaluation rows grow the bank they read, under the largest cap
    main: bool = False  # the learner eval.py scores with the bank at every cap (the others are its baselines)

    @property
    def settings(self) -> dict:
        """What ``train.py --method <name>`` applies on top of a preset (``config.replace`` form)."""
        return dict(method=dict(learner=self.name, **self.method))


EFN = Declaration(
    name="efn", label="+EFN", style="EFN", train_flag="(the default)", retrieves=True, grows=True, main=True,
    inputs=LearnerInputs(retrieval=True, row_slots=True, state=False, prev_frame=False, bank_memory=False,
                         reads="EFN's retrieved experience"))
# The baselines of App. B.4 train on the env reward alone (no similarity terms, no success bonus, which enters only
# with the dense reward); ResAct with App. B.4's full inputs.
RESACT = Declaration(
    name="resact", label="+ResAct", style="ResAct-style", train_flag="--method resact (or --no_retrieval)",
    method=dict(state_inputs=True, **ENV_REWARD),
    inputs=LearnerInputs(retrieval=False, row_slots=True, state=False, prev_frame=True, bank_memory=False,
                         reads="the token difference and the previous action (a ResAct-style policy)"))
R2A = Declaration(
    name="r2a", label="+R2A", style="R2A-style", train_flag="--method r2a", method=dict(ENV_REWARD), grows=True,
    inputs=LearnerInputs(retrieval=False, row_slots=False, state=True, prev_frame=False, bank_memory=True,
                         reads="its own retrieval context over the bank (an R2A-style policy)"))
GCTTT = Declaration(
    name="gcttt", label="+GC-TTT", style="GC-TTT-style", train_flag="--method gcttt", method=dict(ENV_REWARD),
    inputs=LearnerInputs(retrieval=False, row_slots=False, state=True, prev_frame=False, bank_memory=False,
                         reads="the state and goal (a GC-TTT-style policy)"))

BUILTIN = {d.name: d for d in (EFN, RESACT, R2A, GCTTT)}  # in table order after the main learner
LEARNERS = tuple(BUILTIN)  # the learners efn-jax ships (``names()``: with those of entry points)
MAIN = EFN.name
LEARNER_SETTINGS = {name: d.settings for name, d in BUILTIN.items()}  # --method's settings of each shipped learner
# train.py --no_retrieval, and a config.json written before ``method.learner`` existed: the frame-only ResAct
NO_RETRIEVAL = RESACT.name


@functools.cache
def plugins() -> tuple[Any, ...]:
    """The ``Learner`` of every entry point in ``ENTRY_POINTS``, loaded (importing its module) on the first call."""
    from importlib.metadata import entry_points

    found = tuple(point.load() for point in entry_points(group=ENTRY_POINTS))
    for learner in found:
        if learner.name in BUILTIN:
            raise ValueError(f"an entry point of {ENTRY_POINTS!r} declares learner {learner.name!r}, which efn-jax "
                             "ships: give it another name")
    return found


def declared() -> dict[str, Declaration]:
    """Every learner's declaration: the shipped ones, then those of entry points."""
    return {**BUILTIN, **{learner.name: learner.declaration for learner in plugins()}}


def names() -> tuple[str, ...]:
    return tuple(declared())


def is_declared(name: str) -> bool:
    """Whether ``name`` is a learner's (a shipped one is found without loading any entry point)."""
    return name in BUILTIN or name in declared()


def named(name: str, shipped: dict, every: Callable[[], dict]):
    """``shipped[name]``, else ``every()[name]`` (which loads the entry points); a ValueError naming the valid names
    otherwise. A shipped learner is found without loading any entry point."""
    if name in shipped:
        return shipped[name]
    found = every()
    if name not in found:
        raise ValueError(f"unknown learner {name!r}; valid: {', '.join(found)}")
    return found[name]


def declaration(name: str) -> Declaration:
    """The learner ``name``'s declaration; a ValueError naming the valid ones otherwise."""
    return named(name, BUILTIN, declared)


def with_learner(config, learner: str):
    """``config`` (an ``EFNConfig``) trained as ``learner``: its declaration's settings applied."""
    return config.replace(**declaration(learner).settings)


@dataclasses.dataclass(frozen=True)
class R2AConfig:
    """The R2A-style retrieval context (App. B.4; sizes ours, the paper gives none): a key/query MLP of one hidden
    layer shared by keys and queries, ``neighbours`` cosine nearest bank rows, one attention head of ``key_dim``."""

    neighbours: int = 8  # K
    key_dim: int = 64  # d of q_t, k_i and the attention logits q_t^T W_a s~_i / sqrt(d)
    hidden: int = 128  # hidden width of f_key = f_query

    def __post_init__(self):
        for name in ("neighbours", "key_dim", "hidden"):  # numbers, for the comparisons below
            value = getattr(self, name)
            if value is None or isinstance(value, str):
                raise ValueError(f"{R2A.name}.{name} must be a number, got {value!r}")
        if min(self.neighbours, self.key_dim, self.hidden) < 1:
            raise ValueError(f"{R2A.name} sizes must be positive, got {self}")


@dataclasses.dataclass(frozen=True)
class GCTTTConfig:
    """The GC-TTT-style test-time adaptation (App. B.4; values ours, the paper gives none): before an episode score
    D's transitions by cos(z_0, z_i) + lam cos(e(g*), e(g_i)), keep the ``top_m`` best, of those the
    ``keep_percent`` % with the highest trajectory return, and take ``steps`` Adam steps of rate ``lr`` on the
    behaviour-cloning loss of the actor's output head. D is the offline bank and ``replay_rollouts_per_task``
    rollouts per task of the pre-trained (stochastic) policy, collected when its training ends."""

    top_m: int = 256
    keep_percent: float = 25.0
    steps: int = 10
    lr: float = 3e-4
    lam: float = 1.0
    replay_rollouts_per_task: int = 64

    def __post_init__(self):
        section, finite = GCTTT.name, math.isfinite
        for name in ("top_m", "keep_percent", "steps", "lr", "replay_rollouts_per_task"):  # numbers, for below
            value = getattr(self, name)
            if value is None or isinstance(value, str):
                raise ValueError(f"{section}.{name} must be a number, got {value!r}")
        if self.top_m < 1 or self.steps < 0 or not 0 < self.keep_percent <= 100 or self.lr <= 0:
            raise ValueError(f"{section} needs top_m >= 1, steps >= 0, 0 < keep_percent <= 100 and lr > 0, got {self}")
        if self.replay_rollouts_per_task < 0:
            raise ValueError(f"replay_rollouts_per_task must be >= 0, got {self.replay_rollouts_per_task}")
        check_fields(section, self, (("keep_percent", finite, "finite"), ("lr", finite, "finite"),
                                     ("lam", lambda v: finite(v) and v >= 0, "finite and >= 0")))

    @property
    def keep(self) -> int:
        """How many of the ``top_m`` relevant transitions the adaptation clones."""
        return max(1, round(self.top_m * self.keep_percent / 100))
