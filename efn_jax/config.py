"""Frozen configuration dataclasses and the named presets ``smoke``, ``default``, ``fast``, ``paper`` and ``sites``.

Every knob of the method lives here (or in the module that owns the equation: ``RewardConfig`` in
``reward.py``, ``RetrievalConfig`` in ``retrieval.py``). Configs are frozen and hashable, so they can be
passed as static arguments to ``jax.jit``. ``to_dict``/``from_dict`` give the JSON form written into
checkpoints and exported policies.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

from efn_jax.errors import check_fields
from efn_jax.retrieval import RetrievalConfig
from efn_jax.reward import RewardConfig, RewardNormConfig


@dataclasses.dataclass(frozen=True)
class Shapes:
    """The latent interface of the frozen base policy (SPEC "The latent interface")."""

    num_tokens: int = 16  # L: visual/scene tokens per frame
    token_dim: int = 64  # C: channels per token (= key size d_k)
    action_tokens: int = 4  # T_a: latent action tokens per decision
    action_dim: int = 16  # D_a: channels per latent action token
    instruction_dim: int = 384  # D_l: instruction embedding (MiniLM-L6 gives 384)

    def __post_init__(self):
        check_fields("shapes", self, ((name, lambda v: v >= 1, ">= 1") for name in
                                      ("num_tokens", "token_dim", "action_tokens", "action_dim", "instruction_dim")))

    @property
    def token_shape(self) -> tuple[int, int]:
        return (self.num_tokens, self.token_dim)

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.action_tokens, self.action_dim)


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """EFN actor and critic sizes (App. B.3)."""

    width: int = 128  # model width (paper: 1024)
    num_heads: int = 4
    actor_latents: int = 4  # MAP seeds per view in the actor
    critic_latents: int = 1  # MAP seeds per view in the critic
    encoder_layers: int = 2  # pre-norm Transformer layers over the T_a action tokens
    ffn_multiplier: int = 2  # SwiGLU hidden = ffn_multiplier * width
    head_hidden: int = 256  # hidden width of the 3-layer MLP heads
    dropout: float = 0.0  # dropout in the actor's feed-forward block (train mode only)
    residual_scale: float = 0.5  # |residual| <= residual_scale (tanh-squashed), in latent units
    # The bound in control units: training derives residual_scale = residual_control / the decoder's gain
    # (efn_jax.residual.derive_scale), so that a saturated residual moves any base policy's control alike. None:
    # residual_scale as given.
    residual_control: float | None = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    mean_init_scale: float = 0.0  # the mean head starts at zero: at init the deterministic EFN executes a0 exactly
    init_log_std: float = 0.0  # bias of the log-std head at init (pre-tanh std = exp(init_log_std))
    dtype: str = "float32"  # compute dtype; params stay float32

    def __post_init__(self):
        section, finite, dtypes = "network", math.isfinite, ("float32", "bfloat16", "float16")
        check_fields(section, self, (
                ("width", lambda v: v >= 1, ">= 1"), ("num_heads", lambda v: v >= 1, ">= 1"),
                ("actor_latents", lambda v: v >= 1, ">= 1"), ("critic_latents", lambda v: v >= 1, ">= 1"),
                ("encoder_layers", lambda v: v >= 0, ">= 0"), ("ffn_multiplier", lambda v: v >= 1, ">= 1"),
                ("head_hidden", lambda v: v >= 1, ">= 1"), ("dropout", lambda v: 0 <= v < 1, "in [0, 1)"),
                ("residual_scale", lambda v: finite(v) and v > 0, "finite and > 0"),
                ("residual_control", lambda v: v is None or (finite(v) and v > 0), "none or finite and > 0"),
                ("log_std_min", finite, "finite"), ("log_std_max", finite, "finite"),
                ("mean_init_scale", lambda v: finite(v) and v >= 0, "finite and >= 0"),
                ("init_log_std", finite, "finite"),
                ("dtype", lambda v: v in dtypes, f"one of {', '.join(dtypes)}")))
        if self.width % self.num_heads:
            raise ValueError(f"network.width ({self.width}) must be a multiple of network.num_heads "
                             f"({self.num_heads})")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"network.log_std_min must be < network.log_std_max ({self.log_std_max}), got "
                             f"{self.log_std_min}")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Soft Actor-Critic hyperparameters (App. B.2)."""

    gamma: float = 0.98
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 0.1
    entropy_kappa: float = 0.25  # target entropy = -kappa * dim(residual)
    # Fixed at every num_envs (not scaled with it, unlike SPEC.md's default): 2,048 samples per actor step, i.e. 8
    # replayed samples per new transition at 256 envs, 2 at 1,024, 0.5 at 4,096. Every measured throughput and
    # learning figure used these values; --set sac.batch_size=B --set sac.updates_per_step=U changes them.
    batch_size: int = 256
    updates_per_step: int = 8  # gradient steps per actor step (one actor step = all envs step once)
    replay_capacity: int = 200_000
    # Gradient steps in which only the critics learn (the actor and alpha stay as initialised): the critic first
    # learns the value of the base policy's actions before the actor moves away from them.
    actor_warmup: int = 0
    # The entropy target as the pre-tanh std it asks for, relative to the residual's range: H_target = dim *
    # (log(target_std * residual_scale) + log(2 pi e) / 2), so the exploration noise settles at that fraction of the
    # range whatever the base policy. None: the paper's -entropy_kappa * dim (absolute: the same noise in latent
    # units for every decoder).
    target_std: float | None = None
    # Adam over the actor's (and the critics') parameters concatenated into one vector (optax.flatten) instead of
    # leaf by leaf: the same update, in fewer, larger kernels. Opt-in until timed on a GPU; it changes the layout of
    # the optimizer state in a training checkpoint, so a run resumes only with the setting it was saved with.
    flat_optimizer: bool = False

    def __post_init__(self):
        section, finite = "sac", math.isfinite
        positive = lambda v: finite(v) and v > 0
        check_fields(section, self, (
                ("gamma", lambda v: 0 <= v <= 1, "in [0, 1]"), ("tau", lambda v: 0 < v <= 1, "in (0, 1]"),
                ("actor_lr", positive, "finite and > 0"), ("critic_lr", positive, "finite and > 0"),
                ("alpha_lr", positive, "finite and > 0"), ("init_alpha", positive, "finite and > 0"),
                ("entropy_kappa", lambda v: finite(v) and v >= 0, "finite and >= 0"),
                ("batch_size", lambda v: v >= 1, ">= 1"), ("updates_per_step", lambda v: v >= 1, ">= 1"),
                ("replay_capacity", lambda v: v >= self.batch_size, f"at least sac.batch_size ({self.batch_size})"),
                ("actor_warmup", lambda v: v >= 0, ">= 0"),
                ("target_std", lambda v: v is None or positive(v), "none or finite and > 0")))
        if self.flat_optimizer not in (True, False):
            raise ValueError(f"sac.flat_optimizer must be true or false, got {self.flat_optimizer!r}")


REWARD_SOURCES = ("dense", "env")
EXPERIENCE_CONTEXTS = ("step", "transition", "correction")
RETRIEVED_ACTIONS = ("base", "executed")
# What is trained (paper Sec. 4, App. B.4): EFN, or one of the residual baselines on the same frozen base policy
LEARNERS = ("efn", "resact", "r2a", "gcttt")
# The encoder tokens that carry the robot's own state in the bundled MJX suites (envs/encoder.py: 0 the gripper's
# position, velocity and opening, 13 the two fingers' closures and velocities): f_prop of App. B.4
PROPRIO_TOKENS = (0, 13)


@dataclasses.dataclass(frozen=True)
class MethodConfig:
    """What is trained: EFN, one of its ablations (the paper's ablation table) or a baseline of App. B.4.

    ``learner``: "efn"; "resact", the residual on (F_t, F_t - F_{t-1}, a_{t-1}) without retrieval; "r2a", the
    residual whose actor and critic read a learned retrieval context u_t (``efn_jax.r2a``); "gcttt", a goal-conditioned
    residual adapted by behaviour cloning before each evaluation episode (``efn_jax.gcttt``). ``use_retrieval`` (a
    property) is True for EFN alone: the learners whose networks read a row that ``retrieval.retrieve`` returned."""

    learner: str = "efn"
    # "dense": Eq. 13 (normalised by ``reward_norm``); "env": the env's sparse success (w/o dense, the baselines)
    reward_source: str = "dense"
    direct_action: bool = False  # True: no base action; the actor's output is the whole latent action
    deterministic: bool = False  # True: w/o SAC (deterministic actor, no entropy term)
    # Added to the training reward of a transition that ends an episode successfully, which then counts as a true
    # terminal (discount 0). 0 = the paper's dense reward alone; with it, the env's success flag enters the return.
    success_bonus: float = 0.0
    # What the networks read of the retrieved experience: "step", App. B.3's (F_hat, a_hat); "transition", Sec.
    # 3.3-3.4's (F_hat, a_hat, F_hat+) and the instruction l (``networks.uses_transition``); "correction", the
    # transition plus what the retrieved step did differently from the base policy there, a_hat - a0_hat, and how
    # its frame differs from the current one, F_hat - F_t (``networks.uses_correction``). EFN only, as the next.
    experience_context: str = "step"
    # a_hat: the stored base action a0 of the retrieved step ("base", App. B.1's tuple) or the latent action that
    # was executed there ("executed": a0 + Delta a for rollouts grown by EFN, a0 for the base policy's).
    retrieved_action: str = "base"
    # ResAct: the networks also read the instruction embedding e(l) and the proprioception f_prop (App. B.4's
    # s_t^ResAct = [f_vis, d_t, a_{t-1}, f_prop, e(l)]); False: the frame-only inputs of the RESULTS.md runs. R2A and
    # GC-TTT read both always (their state s_t = [f_vis, f_prop, e(l)]).
    state_inputs: bool = False
    # f_prop: the base policy's tokens that encode the robot's own state (``PROPRIO_TOKENS``); the scripted base
    # policy exposes no proprioceptive vector, its frozen encoder's gripper and finger tokens are one
    proprio_tokens: tuple[int, ...] = PROPRIO_TOKENS

    def __post_init__(self):
        for name, value, valid in (("learner", self.learner, LEARNERS),
                                   ("reward_source", self.reward_source, REWARD_SOURCES),
                                   ("experience_context", self.experience_context, EXPERIENCE_CONTEXTS),
                                   ("retrieved_action", self.retrieved_action, RETRIEVED_ACTIONS)):
            if value not in valid:
                raise ValueError(f"{name} must be one of {valid}, got {value!r}")
        for name in ("direct_action", "deterministic", "state_inputs"):
            if getattr(self, name) not in (True, False):
                raise ValueError(f"method.{name} must be true or false, got {getattr(self, name)!r}")
        if self.proprio_tokens is None or isinstance(self.proprio_tokens, str):
            raise ValueError(f"method.proprio_tokens must be token indices, got {self.proprio_tokens!r}")
        object.__setattr__(self, "proprio_tokens", tuple(int(i) for i in self.proprio_tokens))
        if self.state_inputs and self.learner == "efn":
            raise ValueError("state_inputs is a ResAct switch (R2A and GC-TTT always read l and f_prop; EFN reads l "
                             "through retrieval, or with experience_context='transition')")
        section = "method"
        check_fields(section, self, (("success_bonus", math.isfinite, "finite"),
                               ("proprio_tokens", lambda v: all(i >= 0 for i in v), "token indices >= 0")))

    @property
    def use_retrieval(self) -> bool:
        """Whether the networks read a row that EFN's retrieval returned (``learner == "efn"``)."""
        return self.learner == "efn"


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
                raise ValueError(f"r2a.{name} must be a number, got {value!r}")
        if min(self.neighbours, self.key_dim, self.hidden) < 1:
            raise ValueError(f"r2a sizes must be positive, got {self}")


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
        # numbers, for the comparisons below
        for name in ("top_m", "keep_percent", "steps", "lr", "replay_rollouts_per_task"):
            value = getattr(self, name)
            if value is None or isinstance(value, str):
                raise ValueError(f"gcttt.{name} must be a number, got {value!r}")
        if self.top_m < 1 or self.steps < 0 or not 0 < self.keep_percent <= 100 or self.lr <= 0:
            raise ValueError(f"gcttt needs top_m >= 1, steps >= 0, 0 < keep_percent <= 100 and lr > 0, got {self}")
        if self.replay_rollouts_per_task < 0:
            raise ValueError(f"replay_rollouts_per_task must be >= 0, got {self.replay_rollouts_per_task}")
        section, finite = "gcttt", math.isfinite
        check_fields(section, self, (("keep_percent", finite, "finite"), ("lr", finite, "finite"),
                               ("lam", lambda v: finite(v) and v >= 0, "finite and >= 0")))

    @property
    def keep(self) -> int:
        """How many of the ``top_m`` relevant transitions the adaptation clones."""
        return max(1, round(self.top_m * self.keep_percent / 100))


ADMISSIONS = ("success", "success_near", "all")
BANK_SOURCES = ("base", "demos")


@dataclasses.dataclass(frozen=True)
class BankConfig:
    """The training bank. ``source="base"`` (App. C.1): ``rollouts_per_task`` base-policy rollouts per task (and
    site), of which ``admission`` decides which are kept. ``source="demos"``: successful demonstrations of the
    spec's demonstrator (a controller that sees what the base policy cannot, e.g. a deployment site's camera
    shift), the i-th site of the spec's range holding ``demo_levels[i % len(demo_levels)]`` per task, so that the
    actor trains with every bank size it meets at deployment (``efn_jax.demos``). Either holds every admitted
    rollout (one slot each): no cap or retention rule acts on it.

    ``grow``: the actor's own successful training episodes join the bank as training goes (their executed
    action a0 + Delta a), up to ``grow_cap`` of them per task and site (``efn_jax.training``, one group only)."""

    rollouts_per_task: int = 64
    admission: str = "all"  # "success", "success_near" or "all" rollouts
    source: str = "base"
    demo_levels: tuple[int, ...] = (0, 1, 2, 4, 8, 16)
    grow: bool = False
    grow_cap: int = 8

    def __post_init__(self):
        if self.admission not in ADMISSIONS:
            raise ValueError(f"unknown admission {self.admission!r}; use one of {', '.join(ADMISSIONS)}")
        if self.source not in BANK_SOURCES:
            raise ValueError(f"unknown bank source {self.source!r}; use one of {', '.join(BANK_SOURCES)}")
        for name in ("rollouts_per_task", "grow_cap"):  # numbers, for the comparisons below
            value = getattr(self, name)
            if value is None or isinstance(value, str):
                raise ValueError(f"bank.{name} must be a number, got {value!r}")
        if self.rollouts_per_task < 1:
            raise ValueError(f"rollouts_per_task must be >= 1, got {self.rollouts_per_task}")
        if self.demo_levels is None or isinstance(self.demo_levels, str):
            raise ValueError(f"bank.demo_levels must be counts >= 0, got {self.demo_levels!r}")
        object.__setattr__(self, "demo_levels", tuple(int(v) for v in self.demo_levels))
        if not self.demo_levels or min(self.demo_levels) < 0:
            raise ValueError(f"demo_levels must be counts >= 0, got {self.demo_levels}")
        if self.grow_cap < 1:
            raise ValueError(f"grow_cap must be >= 1, got {self.grow_cap}")
        if self.grow not in (True, False):
            raise ValueError(f"bank.grow must be true or false, got {self.grow!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Outer training loop."""

    num_envs: int = 256
    total_steps: int = 2_000_000  # env decision steps over all envs
    steps_per_epoch: int = 50  # actor steps per jitted epoch (one lax.scan)
    seed: int = 0
    eval_episodes: int = 1_024
    log_every: int = 1  # epochs
    checkpoint_every: int = 10  # epochs
    # Data-parallel groups (efn_jax.parallel): each owns num_envs / groups envs, its replay buffer (capacity /
    # groups) and samples batch_size / groups per gradient step; gradients are averaged over the groups.
    # train.py sets it to the number of devices (--devices); it must be a multiple of them.
    groups: int = 1
    bank_placement: str = "auto"  # "auto" | "replicated" | "sharded" (rows split over the devices)
    bank_replicate_fraction: float = 0.25  # auto: replicate while the bank takes <= this of one device's memory

    def __post_init__(self):
        for name in ("groups", "num_envs"):  # numbers, for the comparisons below
            value = getattr(self, name)
            if value is None or isinstance(value, str):
                raise ValueError(f"train.{name} must be a number, got {value!r}")
        if self.groups < 1 or self.num_envs % self.groups:
            raise ValueError(f"groups ({self.groups}) must be >= 1 and divide num_envs ({self.num_envs})")
        if self.bank_placement not in ("auto", "replicated", "sharded"):
            raise ValueError(f"unknown bank_placement {self.bank_placement!r}; use auto, replicated or sharded")
        section = "train"
        check_fields(section, self, (
                ("num_envs", lambda v: v >= 1, ">= 1"), ("total_steps", lambda v: v >= 1, ">= 1"),
                ("steps_per_epoch", lambda v: v >= 1, ">= 1"), ("seed", lambda v: v == int(v), "an integer"),
                ("eval_episodes", lambda v: v >= 0, ">= 0 (0 skips the final evaluation)"),
                ("log_every", lambda v: v >= 1, ">= 1"), ("checkpoint_every", lambda v: v >= 1, ">= 1"),
                ("bank_replicate_fraction", lambda v: 0 < v <= 1, "in (0, 1]")))


@dataclasses.dataclass(frozen=True)
class EFNConfig:
    name: str = "default"
    shapes: Shapes = Shapes()
    network: NetworkConfig = NetworkConfig()
    retrieval: RetrievalConfig = RetrievalConfig()
    reward: RewardConfig = RewardConfig()
    reward_norm: RewardNormConfig = RewardNormConfig()
    sac: SACConfig = SACConfig()
    method: MethodConfig = MethodConfig()
    bank: BankConfig = BankConfig()
    train: TrainConfig = TrainConfig()
    r2a: R2AConfig = R2AConfig()
    gcttt: GCTTTConfig = GCTTTConfig()

    def replace(self, **sections) -> "EFNConfig":
        """``cfg.replace(sac=dict(batch_size=64))`` updates fields inside a section."""
        updates = {}
        for section, value in sections.items():
            current = getattr(self, section)
            if isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            updates[section] = value
        return dataclasses.replace(self, **updates)


_SECTIONS = {
    "shapes": Shapes,
    "network": NetworkConfig,
    "retrieval": RetrievalConfig,
    "reward": RewardConfig,
    "reward_norm": RewardNormConfig,
    "sac": SACConfig,
    "method": MethodConfig,
    "bank": BankConfig,
    "train": TrainConfig,
    "r2a": R2AConfig,
    "gcttt": GCTTTConfig,
}


def _parse_field(text: str, current: Any, name: str):
    if text.lower() == "none":
        return None
    kind = type(current)
    if kind is tuple:  # a comma list of integers
        try:
            return tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise ValueError(f"{name} takes a comma list of integers, got {text!r}") from None
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"{name} takes true or false, got {text!r}")
        return text.lower() in ("true", "1")
    if kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            raise ValueError(f"{name} takes a {kind.__name__}, got {text!r}") from None
    if current is None:  # an optional number that is unset by default
        try:
            return float(text)
        except ValueError:
            return text
    return text


def override(config: EFNConfig, assignments) -> EFNConfig:
    """``override(cfg, ["sac.batch_size=128", "network.residual_scale=0.2"])``: set fields by dotted name,
    each value parsed as the field's type. Unknown sections or fields raise a ValueError naming them. A residual
    scale given in latent units turns off its derivation from ``residual_control`` (unless that is set too)."""
    sections: dict[str, dict] = {}
    names = [item.partition("=")[0].strip() for item in assignments]
    if "network.residual_scale" in names and "network.residual_control" not in names:
        sections["network"] = {"residual_control": None}
    for item in assignments:
        name, sep, text = item.partition("=")
        section, dot, field = name.strip().partition(".")
        if not sep or not dot:
            raise ValueError(f"expected section.field=value, got {item!r}")
        if section not in _SECTIONS:
            raise ValueError(f"unknown config section {section!r}; valid: {', '.join(_SECTIONS)}")
        fields = {f.name for f in dataclasses.fields(_SECTIONS[section])}
        if field not in fields:
            raise ValueError(f"unknown field {field!r} of section {section!r}; valid: {', '.join(sorted(fields))}")
        current = getattr(getattr(config, section), field)
        sections.setdefault(section, {})[field] = _parse_field(text.strip(), current, name)
    return config.replace(**sections)


def to_dict(config: EFNConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(data: dict[str, Any]) -> EFNConfig:
    """Inverse of ``to_dict``; unknown keys raise so that a config from another version is not half-read."""
    kwargs: dict[str, Any] = {"name": data.get("name", "default")}
    for key, cls in _SECTIONS.items():
        section = dict(data.get(key, {}))
        if key == "method" and "use_retrieval" in section:  # configs written before ``learner`` existed
            if not section.pop("use_retrieval"):
                section.setdefault("learner", "resact")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(section) - known
        if unknown:
            raise ValueError(f"config section {key!r} has unknown fields {sorted(unknown)}")
        kwargs[key] = cls(**section)
    unknown_sections = set(data) - set(_SECTIONS) - {"name"}
    if unknown_sections:
        raise ValueError(f"config has unknown sections {sorted(unknown_sections)}")
    return EFNConfig(**kwargs)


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


# The residual a policy on the shipped suites may add, in control units (the scripted codec's +-0.5 latent), and the
# exploration it starts with and settles at: a pre-tanh std of 0.38, relative to the range (the paper's entropy
# target -0.25 per dimension at the scripted codec's range). With both relative to the decoder, a learned base
# policy's more sensitive head gets the same start as the scripted one (efn_jax.residual).
RESIDUAL_CONTROL = 0.125
EXPLORATION_STD = 0.38


def _bounded(network: NetworkConfig = NetworkConfig(), control: float = RESIDUAL_CONTROL,
             std: float = EXPLORATION_STD) -> NetworkConfig:
    """``network`` with its residual bounded in control units and its initial exploration std ``std``."""
    return dataclasses.replace(network, residual_control=control, init_log_std=math.log(std))


def default() -> EFNConfig:
    """Small shapes for the shipped MJX suites: 256 envs train fast on one GPU. The residual is bounded in control
    units and explores with a fixed fraction of its range (``RESIDUAL_CONTROL``, ``EXPLORATION_STD``)."""
    return EFNConfig(name="default", network=_bounded(), sac=SACConfig(target_std=EXPLORATION_STD))


def paper() -> EFNConfig:
    """The paper's shapes (tokens 256x4096, latent action 4x4096, width 1024, 2 encoder layers) and its SAC
    schedule (batch 32, one update per env step)."""
    return EFNConfig(
        name="paper",
        shapes=Shapes(num_tokens=256, token_dim=4096, action_tokens=4, action_dim=4096, instruction_dim=4096),
        network=NetworkConfig(width=1024, num_heads=8, encoder_layers=2, head_hidden=1024, dropout=0.1,
                              dtype="bfloat16"),
        sac=SACConfig(batch_size=32, updates_per_step=1),
        train=TrainConfig(num_envs=1),
    )


def fast() -> EFNConfig:
    """``default`` with the SAC settings that learn in a few minutes of wall time at ~1024 envs on one GPU
    (bench/results/learning/README.md): 32 gradient steps of batch 512 per actor step, a success bonus of 5
    (normalised reward units) on successful episode ends, Polyak tau 0.02 (App. B.2: 0.005), Adam 1e-3 for actor
    and critic (App. B.2: 3e-4) and initial alpha 0.01. Under the paper's values (``default``) no run of <= 13k
    gradient steps beat the base policy; this preset did on spatial and long within 8 minutes each. Which of the
    five changes matters has not been measured."""
    return EFNConfig(name="fast", network=_bounded(),
                     sac=SACConfig(batch_size=512, updates_per_step=32, tau=0.02, actor_lr=1e-3, critic_lr=1e-3,
                                   init_alpha=0.01, target_std=EXPLORATION_STD, actor_warmup=FAST_ACTOR_WARMUP),
                     method=MethodConfig(success_bonus=5.0))


FAST_ACTOR_WARMUP = 1024  # fast's critic-only gradient steps: 32 of its actor steps, about two thirds of one epoch


SITE_RESIDUAL_CONTROL = 1.0  # control units: a site's camera shift needs the whole grasp and the grip (envs/README)
SITE_EXPLORATION_STD = 0.05
# The actor's Adam step and its critic-only start at sites: with a range 8x the fixed scene's, fast's actor step
# (1e-3) drove the zero-initialised mean head to saturation within 600 updates (residual norm 7.3 in the first
# epoch, the frozen policy at 0% on the held-out sites; bench/results/README.md "Site demonstrations")
SITE_ACTOR_LR = 3e-5
SITE_ACTOR_WARMUP = 2048
SITE_LOG_STD_MAX = -1.4  # pre-tanh std <= 0.25 (a quarter of the range)


def sites() -> EFNConfig:
    """``fast`` for deployment sites (envs' ``sites`` option), where only a site's experience tells the residual
    what the current frame cannot (README "Deployment sites"). The training bank holds the spec's site
    demonstrations, 0 to 16 per task depending on the site (``BankConfig.demo_levels``; ``bank.grow`` adds the
    actor's own successes); retrieval keeps to the episode's site and exact task and takes the best row in training
    as at evaluation; the networks read the retrieved transition (F_hat, a_hat, F_hat+) and l, a_hat as executed
    there (the "correction" context, which adds a_hat - a0_hat and F_hat - F_t, did worse on the CPU site toy:
    bench/results/README.md "Site demonstrations"). The residual may move the control by a
    whole unit (a corrected grasp needs it: with the fixed scene's 1/8 even a privileged correction stays at the
    base policy's success, bench/results/README.md "Site demonstrations"), exploring with 5% of that range. With
    that much authority the dense reward of Eq. 13 was gamed (its motion term pays for moving, [p]_+ for returning
    after moving away: training reward -0.10 -> +0.12 while success fell 41% -> 0%), so the residual learns from
    the env's success, as the baselines do, and the retrieved experience enters through the networks' inputs."""
    config = fast()
    network = _bounded(config.network, SITE_RESIDUAL_CONTROL, SITE_EXPLORATION_STD)
    return dataclasses.replace(
        config, name="sites", bank=BankConfig(source="demos"), reward=RewardConfig(),
        network=dataclasses.replace(network, log_std_max=SITE_LOG_STD_MAX),
        sac=dataclasses.replace(config.sac, target_std=SITE_EXPLORATION_STD, actor_lr=SITE_ACTOR_LR,
                                actor_warmup=SITE_ACTOR_WARMUP),
        retrieval=dataclasses.replace(config.retrieval, task_match="exact", selection="argmax"),
        method=dataclasses.replace(config.method, experience_context="transition", retrieved_action="executed",
                                   reward_source="env"))


# ----------------------------------------------------------------------------------------------- learners, ablations
# The settings ``train.py --method`` applies on top of a preset: each baseline of App. B.4 on the env reward alone
# (no similarity terms, no success bonus, which enters only with the dense reward); ResAct with App. B.4's full inputs.
LEARNER_SETTINGS = {
    "efn": {},
    "resact": dict(method=dict(learner="resact", state_inputs=True, reward_source="env")),
    "r2a": dict(method=dict(learner="r2a", reward_source="env")),
    "gcttt": dict(method=dict(learner="gcttt", reward_source="env")),
}

DIRECT_ACTION_SCALE = 4.5  # the largest latent entry of any control in [-1, 1]^4 under the suites' codec (gain 4)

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
    "no_dense": dict(method=dict(reward_source="env")),
    "no_instruction": dict(retrieval=dict(use_instruction_filter=False)),
    "no_efficiency": dict(retrieval=dict(use_efficiency_prior=False)),
    "no_anti_idle": dict(reward=dict(w_lazy=0.0)),
    "direct_action": dict(method=dict(direct_action=True),
                          network=dict(residual_scale=DIRECT_ACTION_SCALE, residual_control=None)),
    "no_success_bonus": dict(method=dict(success_bonus=0.0)),
}


def demo_levels(most: int) -> tuple[int, ...]:
    """The demonstrations per task the training sites hold for ``train.py --site_demos N``: 0, the powers of two
    below N, and N (16: 0, 1, 2, 4, 8, 16)."""
    if most < 0:
        raise ValueError(f"site demonstrations must be >= 0, got {most}")
    return tuple(sorted({0, most} | {2 ** k for k in range(most.bit_length()) if 2 ** k < most}))


def with_learner(config: EFNConfig, learner: str) -> EFNConfig:
    """``config`` trained as ``learner`` (``LEARNER_SETTINGS``)."""
    if learner not in LEARNER_SETTINGS:
        raise ValueError(f"unknown learner {learner!r}; choose one of {', '.join(LEARNER_SETTINGS)}")
    return config.replace(**LEARNER_SETTINGS[learner])


def ablate(config: EFNConfig, name: str) -> EFNConfig:
    """``config`` with the part ``name`` of ``ABLATIONS`` removed (fields of other sections kept)."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; choose one of {', '.join(ABLATIONS)}")
    return config.replace(**ABLATIONS[name])


PRESETS = {"smoke": smoke, "default": default, "paper": paper, "fast": fast, "sites": sites}


def get_preset(name: str) -> EFNConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
