"""The config sections: one frozen dataclass per part of the method, and ``EFNConfig``, which holds them all.

Every field is a static Python value, so a config is hashable and can be a static argument of ``jax.jit`` (a
value computed under a trace goes to the function that reads it as an argument instead). Each section refuses an
out-of-range value in one line naming its field (``errors.check_fields``). The retrieval and reward sections live
here rather than beside their equations so that the config imports no JAX code and no module that reads it.
"""
from __future__ import annotations

import dataclasses
import math
import numbers

from efn_jax.config.learners import MAIN, GCTTTConfig, LearnerInputs, R2AConfig, declaration, is_declared, names
from efn_jax.errors import check_fields
from efn_jax.interface import Shapes  # the base policy's latent interface, a section of every config


# Control units per latent unit of the shipped suites' scripted codec (envs.codec: one latent unit is a quarter of
# the control range): the decoder gain at which a config whose run has not derived its residual scale reads its
# bound, and at which a config saved with a latent residual scale alone is read (``efn_jax.config.parsing``).
REFERENCE_GAIN = 0.25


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
    # The residual's size, its one setting: how far a saturated residual moves the decoded control, in control
    # units, so that it means the same on any base policy's decoder (efn_jax.learning.residual). With
    # method.direct_action there is no base action to correct: the bound is the range of the whole latent action.
    residual_bound: float = 0.125
    # Derived, not a setting: the latent range |Delta a| <= residual_scale (tanh-squashed) the bound comes to on the
    # run's base policy, residual_bound / its decoder's gain (the gain a linear codec states, else the Jacobian's at
    # the offline bank's base actions; 1 with method.direct_action). A training run records it
    # (efn_jax.running.calibration), so that its config.json and its exported policy say what ran. None: not
    # derived yet (the bound is then read at REFERENCE_GAIN).
    residual_scale: float | None = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    mean_init_scale: float = 0.0  # the mean head starts at zero: at init the deterministic EFN executes a0 exactly
    critic_layer_norm: bool = False  # a LayerNorm after each hidden layer of the critics' MLP
    init_log_std: float = 0.0  # bias of the log-std head at init (pre-tanh std = exp(init_log_std))
    dtype: str = "float32"  # compute dtype; params stay float32

    def __post_init__(self):
        section, finite, dtypes = "network", math.isfinite, ("float32", "bfloat16", "float16")
        check_fields(section, self, (
                ("width", lambda v: v >= 1, ">= 1"), ("num_heads", lambda v: v >= 1, ">= 1"),
                ("actor_latents", lambda v: v >= 1, ">= 1"), ("critic_latents", lambda v: v >= 1, ">= 1"),
                ("encoder_layers", lambda v: v >= 0, ">= 0"), ("ffn_multiplier", lambda v: v >= 1, ">= 1"),
                ("head_hidden", lambda v: v >= 1, ">= 1"), ("dropout", lambda v: 0 <= v < 1, "in [0, 1)"),
                ("residual_bound", lambda v: finite(v) and v > 0, "finite and > 0"),
                ("residual_scale", lambda v: v is None or (finite(v) and v > 0), "none or finite and > 0"),
                ("log_std_min", finite, "finite"), ("log_std_max", finite, "finite"),
                ("mean_init_scale", lambda v: finite(v) and v >= 0, "finite and >= 0"),
                ("init_log_std", finite, "finite"),
                ("dtype", lambda v: v in dtypes, f"one of {', '.join(dtypes)}")))
        if self.critic_layer_norm not in (True, False):
            raise ValueError(f"network.critic_layer_norm must be true or false, got {self.critic_layer_norm!r}")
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
    # replayed samples per new transition at 256 envs, 2 at 1,024, 0.5 at 4,096 (the throughput and learning runs of
    # bench/results used these values); --set sac.batch_size=B --set sac.updates_per_step=U changes them.
    batch_size: int = 256
    updates_per_step: int = 8  # gradient steps per actor step (one actor step = all envs step once)
    replay_capacity: int = 200_000
    # Gradient steps in which only the critics learn (the actor and alpha stay as initialised): the critic first
    # learns the value of the base policy's actions before the actor moves away from them.
    actor_warmup: int = 0
    # The entropy target as the pre-tanh std it asks for: H_target = dim * (log(target_std) + log(2 pi e) / 2), the
    # entropy of that Gaussian, in the squashed unit range where log pi lives (efn_jax.learning.residual), so the
    # exploration noise settles at that fraction of the residual's range whatever the base policy. None: the paper's
    # -entropy_kappa * dim.
    target_std: float | None = None
    # Whether the critic's target carries the entropy term, y = r + gamma (min Q' - alpha log pi') (the paper's
    # soft value), or the task's value alone, y = r + gamma min Q' (the entropy then shapes only the actor's loss:
    # it cannot pay the critic for staying in an episode rather than ending it successfully)
    backup_entropy: bool = True
    # Weight of the teacher's distillation term beside SAC's actor loss: the mean squared distance, in the unit
    # range, of the deterministic residual from the teacher's correction (the spec's demonstrator's latent action
    # minus a0 at the actor's own states, DAgger-style). Training only: the exported policy never sees a teacher.
    teacher_weight: float = 0.0
    # The residual is applied to each env's decision with a probability that rises linearly from 0 to 1 over these
    # env decision steps (summed over envs); where it is not applied the env executes a0 and the replay stores a zero
    # residual (progressive exploration). 0: always applied.
    progressive_steps: int = 0
    # The residual's range widened on a schedule: in training the executed residual is clipped to this share of the
    # range at the start, widening linearly to the whole range over ``range_steps`` env decision steps (summed over
    # envs); the replay stores the clipped residual. The actor's output and the exported policy keep the whole
    # range. A half-learned correction clipped stays a step in the teacher's direction rather than a wrong one of
    # full size. 1.0 or range_steps 0: the whole range from the start.
    range_start: float = 1.0
    range_steps: int = 0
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
                ("target_std", lambda v: v is None or positive(v), "none or finite and > 0"),
                ("teacher_weight", lambda v: finite(v) and v >= 0, "finite and >= 0"),
                ("progressive_steps", lambda v: v >= 0, ">= 0"),
                ("range_start", lambda v: finite(v) and 0 < v <= 1, "in (0, 1]"),
                ("range_steps", lambda v: v >= 0, ">= 0")))
        for name in ("flat_optimizer", "backup_entropy"):
            if getattr(self, name) not in (True, False):
                raise ValueError(f"sac.{name} must be true or false, got {getattr(self, name)!r}")



TASK_MATCHES = ("top_n", "exact")
SELECTIONS = ("sample", "argmax")
EXACT_MATCH = 1e-4  # 1 - cos of the same instruction is ~1e-7; the suites' closest two instructions: 0.014
# shortlist algorithms (efn_jax.retrieval.retrieval)
IMPLS = ("two_stage", "plain", "vmap", "pallas", "pallas_interpret")


def _number_or_none(value) -> bool:
    """A static number (not a bool, a string or a traced array) or None."""
    return value is None or (isinstance(value, numbers.Real) and not isinstance(value, bool))


@dataclasses.dataclass(frozen=True)
class RetrievalConfig:
    """Retrieval (Sec. 3.2, 3.4): the instruction filter, the efficiency prior, the top-k shortlist and the softmax over
    it; ``impl`` picks the shortlist algorithm (``efn_jax.retrieval.retrieval``), all return the same rows."""

    k: int = 8  # shortlist size N_k
    temperature: float = 0.05  # softmax temperature tau (the paper uses 0.05 throughout)
    top_n_rollouts: int = 32  # instruction filter: keep the n rollouts whose embeddings are closest
    lam: float = 0.9  # score = lam * cos(q, k_i) + (1 - lam) * g(L_rho(i))
    beta: float = 1.0  # g(L) = exp(-beta * L / ref_length)
    ref_length: float | None = None  # L-bar; None: the mean length of the candidate rollouts
    use_instruction_filter: bool = True
    # The instruction filter: "top_n", the paper's ``top_n_rollouts`` rollouts closest to l*; "exact", every
    # rollout of the same instruction (cos(l*, l_tau) >= 1 - EXACT_MATCH), whatever the bank's size
    task_match: str = "top_n"
    # How training draws the row the actor reads: "sample" from softmax(s-tilde / tau) (Sec. 3.2), or "argmax", the
    # rule of the frozen evaluation, so that training and deployment read the same row
    selection: str = "sample"
    use_efficiency_prior: bool = True
    impl: str = "two_stage"  # shortlist algorithm (efn_jax.retrieval.retrieval's docstring); all return the same rows
    top_k_block: int | None = None  # block size of the two-stage top-k; None: automatic (small banks: plain)

    def __post_init__(self):
        for name in ("k", "temperature", "top_n_rollouts", "lam", "beta"):  # numbers, for the comparisons below
            value = getattr(self, name)
            if value is None or isinstance(value, str):
                raise ValueError(f"retrieval.{name} must be a number, got {value!r}")
        for name in ("use_instruction_filter", "use_efficiency_prior"):
            if getattr(self, name) not in (True, False):
                raise ValueError(f"retrieval.{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("ref_length", "top_k_block"):
            if not _number_or_none(getattr(self, name)):
                raise ValueError(f"retrieval.{name} must be none or a number > 0, got {getattr(self, name)!r}")
        positive = dict(k=self.k, temperature=self.temperature, top_n_rollouts=self.top_n_rollouts,
                        ref_length=1.0 if self.ref_length is None else self.ref_length,
                        top_k_block=1 if self.top_k_block is None else self.top_k_block)
        bad = {name: v for name, v in positive.items() if not v > 0}
        if bad:
            raise ValueError(f"retrieval config needs positive {', '.join(f'{n} (got {v})' for n, v in bad.items())}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"retrieval lam must be in [0, 1], got {self.lam}")
        if not math.isfinite(self.temperature):
            raise ValueError(f"retrieval.temperature must be finite, got {self.temperature}")
        if not (math.isfinite(self.beta) and self.beta >= 0):
            raise ValueError(f"retrieval.beta must be finite and >= 0, got {self.beta}")
        if self.impl not in IMPLS:
            raise ValueError(f"unknown retrieval impl {self.impl!r}; use one of {IMPLS}")
        for name, value, valid in (("task_match", self.task_match, TASK_MATCHES),
                                   ("selection", self.selection, SELECTIONS)):
            if value not in valid:
                raise ValueError(f"retrieval {name} must be one of {valid}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Weights of Eq. 13 (``efn_jax.learning.reward``); defaults are the paper's (App. B.2)."""

    w_abs: float = 0.1  # a = s_next: how close the next frame is to the retrieved successor
    w_prog: float = 20.0  # [p]_+ with p = s_next - s_cur: progress along the retrieved experience
    w_mot: float = 0.3  # m = 1 - s_stay: the scene moved
    w_lazy: float = 20.0  # the anti-idling penalty s_next * n * s_stay, n = [eps - p]_+
    eps: float = 5e-3  # progress below which a step counts as idle
    lam_time: float = 0.01  # a constant cost per step
    # optional lam_res ||Delta a / residual_scale||^2 penalty (Sec. 3.3, the residual in its unit range); it enters
    # the training reward whatever method.reward_source says. Disabled in the paper's final runs.
    lam_res: float = 0.0

    def __post_init__(self):
        check_fields("reward", self, ((name, lambda v: math.isfinite(v) and v >= 0, "finite and >= 0")
                                      for name in ("w_abs", "w_prog", "w_mot", "w_lazy", "eps", "lam_time", "lam_res")))


@dataclasses.dataclass(frozen=True)
class RewardNormConfig:
    """Running reward normaliser: clip(gain * (r - mean) / std, +-clip). The authors' beta code names momentum
    0.002, gain 8 and clip 4; how its gain enters is not documented, so the default gain is 1 (every run in
    bench/results used gain 1) and gain 8 is one ``--set reward_norm.gain=8`` away."""

    enabled: bool = True
    momentum: float = 0.002
    gain: float = 1.0
    clip: float = 4.0

    def __post_init__(self):
        if self.enabled not in (True, False):
            raise ValueError(f"reward_norm.enabled must be true or false, got {self.enabled!r}")
        check_fields("reward_norm", self, (("momentum", lambda v: 0 < v <= 1, "in (0, 1]"),
                                           ("gain", lambda v: math.isfinite(v) and v > 0, "finite and > 0"),
                                           ("clip", lambda v: v > 0, "> 0")))


REWARD_SOURCES = ("dense", "env")
EXPERIENCE_CONTEXTS = ("step", "transition", "correction")
RETRIEVED_ACTIONS = ("base", "executed")
# The encoder tokens that carry the robot's own state in the bundled MJX suites (envs/encoder.py: 0 the gripper's
# position, velocity and opening, 13 the two fingers' closures and velocities): f_prop of App. B.4
PROPRIO_TOKENS = (0, 13)


@dataclasses.dataclass(frozen=True)
class MethodConfig:
    """What is trained: EFN, one of its ablations (the paper's ablation table) or a baseline of App. B.4.

    ``learner``: a learner's name (``efn_jax.config.learners``: EFN, or the baselines ResAct, the residual on (F_t,
    F_t - F_{t-1}, a_{t-1}) without retrieval; R2A, the residual whose actor and critic read a learned retrieval
    context u_t; GC-TTT, a goal-conditioned residual adapted by behaviour cloning before each evaluation episode;
    their code: ``efn_jax.learners``). ``inputs`` (a property) says what its networks read (its declaration's
    ``LearnerInputs``); ``use_retrieval`` is True for the learner whose networks read a row that
    ``retrieval.retrieve`` returned (EFN)."""

    learner: str = MAIN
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
    # The copy path (efn_jax.learning.residual.Copy, EFN only): the retrieved correction a_hat - a0_hat enters the
    # residual with weight w = exp(-copy_lambda d / copy_d95), d = 1 - cos(query key, row key),
    # Delta a = w c_hat + (1 - w) scale y. copy_d95: the bank's 95th-percentile retrieval distance, measured on the
    # training bank when training starts (None until then: the run's config records it).
    copy_path: bool = False
    copy_lambda: float = 10.0
    copy_d95: float | None = None
    # ResAct: the networks also read the instruction embedding e(l) and the proprioception f_prop (App. B.4's
    # s_t^ResAct = [f_vis, d_t, a_{t-1}, f_prop, e(l)]); False: the frame-only inputs of the RESULTS.md runs. R2A and
    # GC-TTT read both always (their state s_t = [f_vis, f_prop, e(l)]).
    state_inputs: bool = False
    # f_prop: the base policy's tokens that encode the robot's own state (``PROPRIO_TOKENS``); the scripted base
    # policy exposes no proprioceptive vector, its frozen encoder's gripper and finger tokens are one
    proprio_tokens: tuple[int, ...] = PROPRIO_TOKENS

    def __post_init__(self):
        if not (isinstance(self.learner, str) and is_declared(self.learner)):
            raise ValueError(f"learner must be one of {names()}, got {self.learner!r}")
        for name, value, valid in (("reward_source", self.reward_source, REWARD_SOURCES),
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
        if self.state_inputs and self.use_retrieval:
            raise ValueError("state_inputs is a ResAct switch (R2A and GC-TTT always read l and f_prop; EFN reads l "
                             "through retrieval, or with experience_context='transition')")
        if self.copy_path not in (True, False):
            raise ValueError(f"method.copy_path must be true or false, got {self.copy_path!r}")
        if self.copy_path and not self.use_retrieval:
            raise ValueError(f"method.copy_path copies EFN's retrieved correction; learner {self.learner!r} "
                             "retrieves no row")
        section = "method"
        check_fields(section, self, (("success_bonus", math.isfinite, "finite"),
                               ("proprio_tokens", lambda v: all(i >= 0 for i in v), "token indices >= 0"),
                               ("copy_lambda", lambda v: math.isfinite(v) and v >= 0, "finite and >= 0"),
                               ("copy_d95", lambda v: v is None or (math.isfinite(v) and v > 0),
                                "none or finite and > 0")))
        if self.success_bonus and self.reward_source == "env":
            raise ValueError(f"method.success_bonus ({self.success_bonus:g}) applies to the dense reward only; the "
                             "env reward already pays 1 for a success: set method.success_bonus=0")

    @property
    def inputs(self) -> LearnerInputs:
        """What the learner's networks read (its declaration's): ResAct reads the state too with
        ``state_inputs``."""
        inputs = declaration(self.learner).inputs
        return dataclasses.replace(inputs, state=True) if self.state_inputs else inputs

    @property
    def use_retrieval(self) -> bool:
        """Whether the networks read a row that EFN's retrieval returned."""
        return declaration(self.learner).inputs.retrieval


ADMISSIONS = ("success", "success_near", "all")
BANK_SOURCES = ("base", "demos")
BANK_PLACEMENTS = ("auto", "replicated", "sharded")


@dataclasses.dataclass(frozen=True)
class BankConfig:
    """The training bank. ``source="base"`` (App. C.1): ``rollouts_per_task`` base-policy rollouts per task (and
    site), of which ``admission`` decides which are kept. ``source="demos"``: successful demonstrations of the
    spec's demonstrator (a controller that sees what the base policy cannot, e.g. a deployment site's camera
    shift), the i-th site of the spec's range holding ``demo_levels[i % len(demo_levels)]`` per task, so that the
    actor trains with every bank size it meets at deployment (``efn_jax.memory.demos``). Either holds every admitted
    rollout (one slot each): no cap or retention rule acts on it.

    ``grow``: the actor's own successful training episodes join the bank as training goes (their executed
    action a0 + Delta a), up to ``grow_cap`` of them per task and site (``efn_jax.running.trainer``, one group only)."""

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
    # Data-parallel groups (efn_jax.running.parallel): each owns num_envs / groups envs, its replay buffer (capacity /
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
        if self.bank_placement not in BANK_PLACEMENTS:
            raise ValueError(f"unknown bank_placement {self.bank_placement!r}; use {', '.join(BANK_PLACEMENTS)}")
        section = "train"
        check_fields(section, self, (
                ("num_envs", lambda v: v >= 1, ">= 1"), ("total_steps", lambda v: v >= 1, ">= 1"),
                ("steps_per_epoch", lambda v: v >= 1, ">= 1"), ("seed", lambda v: v == int(v), "an integer"),
                ("eval_episodes", lambda v: v >= 0, ">= 0 (0 skips the final evaluation)"),
                ("log_every", lambda v: v >= 1, ">= 1"), ("checkpoint_every", lambda v: v >= 1, ">= 1"),
                ("bank_replicate_fraction", lambda v: 0 < v <= 1, "in (0, 1]")))


@dataclasses.dataclass(frozen=True)
class EFNConfig:
    """Every section of one run's config; ``name`` is the preset it started from (``efn_jax.config.presets``)."""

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
        """``cfg.replace(sac=dict(batch_size=64))`` updates fields inside a section. A new residual bound (or a
        switch of ``method.direct_action``) drops the latent scale derived from the old one, unless it is given."""
        updates = {}
        for section, value in sections.items():
            current = getattr(self, section)
            if isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            updates[section] = value
        new = dataclasses.replace(self, **updates)
        network = sections.get("network", {})
        given = not isinstance(network, dict) or "residual_scale" in network  # a whole section, or the scale itself
        rebound = (new.network.residual_bound, new.method.direct_action) != (self.network.residual_bound,
                                                                             self.method.direct_action)
        if rebound and not given and new.network.residual_scale is not None:
            return dataclasses.replace(new, network=dataclasses.replace(new.network, residual_scale=None))
        return new


# The fields a run derives, never set by hand, and the setting each is derived from
DERIVED = {"network.residual_scale": "network.residual_bound"}

# The fields that take one of a fixed set of values, by "section.field" (a CLI offers them as a flag's choices)
CHOICES = {"retrieval.task_match": TASK_MATCHES, "retrieval.selection": SELECTIONS, "retrieval.impl": IMPLS,
           "method.reward_source": REWARD_SOURCES,
           "method.experience_context": EXPERIENCE_CONTEXTS, "method.retrieved_action": RETRIEVED_ACTIONS,
           "bank.admission": ADMISSIONS, "bank.source": BANK_SOURCES, "train.bank_placement": BANK_PLACEMENTS}

