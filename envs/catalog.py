"""The suites' catalogue and builders: the env names (suites, tasks, "all"), the version of what the envs produce,
and ``make`` / ``make_batched``, which build a suite's env with its frozen base policy attached. ``envs`` re-exports
all of it; ``envs.suite`` builds on it without importing the package's ``__init__``."""
from __future__ import annotations

from brax.envs.wrappers.training import VmapWrapper

from envs import bc_policy, tasks
from envs.base_policy import BasePolicy, ControllerConfig
from envs.tabletop import TabletopEnv
from envs.wrappers import FreshAutoResetWrapper

# Bumped whenever what the envs or the base policy produce changes (scene, encoder, codec, controller), so that
# offline banks built by an older version are rebuilt instead of reused (efn_jax.running.experiment.bank_fingerprint).
ENV_VERSION = 6  # 2: latent gain 4 (envs/codec.py); 3: relational scene tokens (envs/encoder.py);
# 4: coarse phase gates of the base policy (envs/base_policy.py ControllerConfig); 5: one codec embedding shared
# by all action tokens (envs/codec.py); 6: deployment sites (the `sites` option: a per-site camera shift of objects
# and regions); without it the envs produce what 5 did


# The versions whose trained runs these envs still serve: 6 only added the `sites` option, so a run of 5 reads the
# same fixed scene (eval.py accepts it).
READS_VERSIONS = (5, ENV_VERSION)


_ENV_KEYS = ("horizon", "num_tokens", "token_dim", "action_tokens", "substeps", "encoder_seed", "token_set", "impl",
             "num_worlds", "sites")
_POLICY_KEYS = ("action_dim", "instruction_dim")


def list_suites() -> tuple[str, ...]:
    """The suite names."""
    return tasks.SUITES


ALL = "all"  # the name of the env over every task of every suite


def list_tasks(suite: str | None = None) -> tuple[str, ...]:
    """Full task names ``suite/task`` of one suite (or of all suites when `suite` is None or "all")."""
    if suite == ALL:
        suite = None
    if suite is not None and suite not in tasks.SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(tasks.SUITES)} (or {ALL!r})")
    return tuple(tasks.full_name(t) for t in tasks.TASKS if suite is None or t.suite == suite)


def _resolve(name: str) -> tuple[int, ...]:
    """Global task ids for a suite name (or "all"), a ``suite/task`` name or a unique bare task name."""
    if name == ALL:
        return tuple(range(len(tasks.TASKS)))
    if name in tasks.SUITES:
        return tasks.task_ids(name)
    full = [tasks.full_name(t) for t in tasks.TASKS]
    if name in full:
        return (full.index(name),)
    bare = [i for i, t in enumerate(tasks.TASKS) if t.name == name]
    if len(bare) == 1:
        return tuple(bare)
    listing = "\n  ".join(("suites: " + ", ".join(tasks.SUITES + (ALL,)),) + tuple(full))
    why = "ambiguous task name" if bare else "unknown env name"
    raise ValueError(f"{why} {name!r}; valid names:\n  {listing}")


BASES = ("scripted", "bc")  # the frozen base policies: envs.base_policy's controller, envs.bc_policy's network


def make(task_or_suite: str, controller: ControllerConfig | None = None, base="scripted", **overrides) -> TabletopEnv:
    """Builds the env of a suite (a task drawn per episode) or of one task, with its base policy
    attached as ``env.base_policy``: ``base`` "scripted" (the scripted controller, tokens from the frozen scene
    encoder), "bc" (the shipped behaviour-cloned network, whose last hidden tokens are ``state.obs``) or a
    `envs.bc_policy.BCPolicy` of other weights. Unknown names raise ValueError listing the valid ones."""
    unknown = set(overrides) - set(_ENV_KEYS) - set(_POLICY_KEYS)
    if unknown:
        raise TypeError(f"unknown overrides {sorted(unknown)}; valid: {_ENV_KEYS + _POLICY_KEYS}")
    ids = _resolve(task_or_suite)
    env_kw = {k: v for k, v in overrides.items() if k in _ENV_KEYS}
    policy_kw = {k: v for k, v in overrides.items() if k in _POLICY_KEYS}
    if base == "scripted":
        env = TabletopEnv(ids, name=task_or_suite, **env_kw)
        env.base_policy = BasePolicy(env, config=controller or ControllerConfig(), **policy_kw)
        return env
    policy = _bc_policy(base, controller, env_kw, policy_kw)
    env = TabletopEnv(ids, name=task_or_suite, observer=policy, **env_kw)
    env.base_policy = policy
    return env


def _bc_policy(base, controller, env_kw: dict, policy_kw: dict):
    """The BC base policy ``base`` names ("bc": the shipped weights), checked against the overrides."""
    if isinstance(base, bc_policy.BCPolicy):
        policy = base
    elif base == "bc":
        policy = bc_policy.shipped()
    else:
        raise ValueError(f"unknown base policy {base!r}; valid: {', '.join(BASES)}")
    if controller is not None:
        raise ValueError("controller configures the scripted base policy; the BC one has none")
    s = policy.shapes
    fixed = dict(num_tokens=s.num_tokens, token_dim=s.token_dim, action_tokens=s.action_tokens,
                 action_dim=s.action_dim, instruction_dim=s.instruction_dim)
    clash = {k: v for k, v in {**env_kw, **policy_kw}.items() if k in fixed and v != fixed[k]}
    if clash:
        raise ValueError(f"the BC base policy has {', '.join(f'{k}={fixed[k]}' for k in clash)}; "
                         f"got {', '.join(f'{k}={v}' for k, v in clash.items())}")
    return policy


def make_batched(task_or_suite: str, num_envs: int, **overrides) -> FreshAutoResetWrapper:
    """`make` + brax's `VmapWrapper` + `FreshAutoResetWrapper`; ``reset`` takes one key."""
    overrides.setdefault("num_worlds", num_envs)
    return FreshAutoResetWrapper(VmapWrapper(make(task_or_suite, **overrides)), num_envs=num_envs)
