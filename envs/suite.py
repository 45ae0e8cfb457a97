"""The MJX suites as the training and evaluation pipeline sees them: ``spec`` builds an ``efn_jax.interface.EnvSpec``.

    spec = envs.spec("spatial")                         # every task of a suite, drawn per episode
    spec = envs.spec("long", tasks="red_cube_red_plate_then_green_box_tray")
    spec = envs.spec("all", physics="warp")             # every task of every suite, MJX's Warp backend
    spec = envs.spec("object", sites=envs.TRAIN_SITES)  # each episode at one of the training sites (envs/sites.py)
    spec = envs.spec("goal", base="bc")                 # the learned base policy (envs/bc_policy.py)
"""
from __future__ import annotations

import functools

from efn_jax.interface import EnvSpec
from envs import catalog, sites as sites_lib, tasks as tasks_lib
from envs.base_policy import DEMONSTRATOR, BasePolicy


def spec(suite: str, tasks: str | None = None, physics: str = "jax", base: str = "scripted", **overrides) -> EnvSpec:
    """The EnvSpec of ``suite`` (or of one of its ``tasks``) on the MJX backend ``physics`` ("jax" or "warp") with
    the frozen base policy ``base`` ("scripted" or "bc", `envs.BASES`); ``overrides`` go to ``envs.make`` (e.g.
    ``horizon=30`` for short test episodes) and into the spec's identity. The identity names a non-scripted base
    (so offline banks and runs of the two bases never mix) and is unchanged for the scripted one. Unknown names and
    a missing warp-lang raise ValueError / ImportError naming the valid choices."""
    task_names = catalog.list_tasks(suite)
    if tasks:
        name = f"{suite}/{tasks}"
        if name not in task_names:
            raise ValueError(f"unknown task {tasks!r} in suite {suite!r}; valid: "
                             + ", ".join(t.split("/", 1)[1] for t in task_names))
        task_names = (name,)
    name = f"{suite}/{tasks}" if tasks else suite
    if "sites" in overrides:  # (first, count) as a list, as identities read back from JSON have it; None: no sites,
        sites = overrides.pop("sites")  # the identity of a spec without the option
        overrides = dict(overrides, **({} if sites is None else {"sites": list(sites_lib.site_range(sites))}))
    if base not in catalog.BASES:
        raise ValueError(f"unknown base policy {base!r}; valid: {', '.join(catalog.BASES)}")
    env = catalog.make(name, impl=physics, base=base, **overrides)  # raises on a bad backend or override
    policy = env.base_policy
    full = [tasks_lib.full_name(t) for t in tasks_lib.TASKS]
    return EnvSpec(
        name=suite, make_env=functools.partial(_batched, name, physics, base, overrides), policy=policy,
        horizon=overrides.get("horizon") or max(tasks_lib.TASKS[full.index(n)].horizon for n in task_names),
        num_task_ids=len(tasks_lib.TASKS), task_ids=tuple(full.index(n) for n in task_names),
        task_names=tuple(task_names),
        identity=dict(env_version=catalog.ENV_VERSION, suite=suite, tasks=tasks, physics=physics,
                      **({} if base == "scripted" else {"base": base}),
                      **({"overrides": dict(sorted(overrides.items()))} if overrides else {})),
        splits_into_groups=physics == "jax",  # Warp keeps every env's contacts in shared arrays
        num_sites=overrides["sites"][1] if "sites" in overrides else 1,
        first_site=overrides["sites"][0] if "sites" in overrides else 0,
        demonstrator=_demonstrator(env, base, overrides),
        relation_token=policy.relation_token if _relational(env, base) else None)


def _relational(env, base: str) -> bool:
    """Whether the tokens hold the object-relative-to-gripper entities (the scripted base's relational encoder)."""
    return base == "scripted" and env.encoder.token_set == "relational" and env.encoder.num_tokens >= 13


def _demonstrator(env, base: str, overrides: dict):
    """The scripted site demonstrator's latent action (``envs.base_policy.DEMONSTRATOR``) on the scripted base; None
    on the BC base, whose latent space no scripted controller can write into."""
    if base != "scripted":
        return None
    policy_kw = {k: overrides[k] for k in ("action_dim", "instruction_dim") if k in overrides}
    return BasePolicy(env, config=DEMONSTRATOR, **policy_kw).latent_action


def _batched(name: str, physics: str, base: str, overrides: dict, num_envs: int):
    return catalog.make_batched(name, num_envs, impl=physics, base=base, **overrides)
