"""Site demonstrations: the corrective experience a deployment starts from (SPEC "Deployment sites").

At a new site the base policy's rollouts repeat its error there (their executed action is a0), so a bank of them
cannot tell the residual what the site needs. A site's bank instead starts from a few successful episodes of the
spec's ``demonstrator``, a controller that sees what the base policy cannot (like a person showing the robot the
task there): each stored step keeps the base policy's a0 at that frame beside the demonstrator's executed latent
action, so a_hat - a0_hat is the correction that site asked for.

    bank = demos.bank(spec, demos.per_site(spec, 8), seed=1000)            # 8 per task at every site of the spec
    bank = demos.bank(spec, demos.levels(spec, (0, 1, 2, 4, 8, 16)), seed=0, room=...)   # training: varied V

Episodes draw their task and site at random, so demonstrations are collected in waves until every (task, site)
holds its count, the first successful episodes of a group (in env order) kept. The evaluation's demonstration curve
takes the first V of each group from one bank of the largest V (``growth.starting_bank(per_task=V)``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax.errors import UsageError
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.collect import append_episodes, run_episodes

MAX_WAVES = 64
DEMO_STREAM = 50_000  # the seed offset of demonstration waves


def per_site(spec, count: int) -> dict:
    """{(task id, site): ``count``} for every task and site of ``spec``."""
    return {(t, s): int(count) for t in spec.task_ids for s in _sites(spec)}


def levels(spec, counts) -> dict:
    """{(task id, site): counts[i % len(counts)]} for the i-th site of ``spec``'s range: every bank size at some
    site (training's ``BankConfig.demo_levels``)."""
    counts = tuple(int(c) for c in counts)
    return {(t, s): counts[i % len(counts)] for i, s in enumerate(_sites(spec)) for t in spec.task_ids}


def _sites(spec) -> range:
    return range(spec.first_site, spec.first_site + spec.num_sites)


def _controller(demonstrator, num_envs: int):
    def control(env_state, base_latent, memory, rng):
        return jax.vmap(demonstrator)(env_state, jax.random.split(rng, num_envs)), memory, None

    return control


def wave_size(need: dict) -> int:
    """Envs per demonstration wave: about twice the demonstrations asked for plus 8 per group (a group's episodes
    come at random), between 64 and 4,096."""
    return min(4096, max(64, 2 * sum(need.values()) + 8 * len(need)))


def bank(spec, need: dict, seed: int, *, room: int = 0, wave_envs: int | None = None, log=None, bar=None):
    """A bank of ``need[(task, site)]`` successful demonstrations per group, with free slots for ``room`` more
    rollouts (growth). ``log`` gets a line per wave; ``bar`` (a tqdm bar over the demonstrations) is advanced by
    those each wave stores. Raises UsageError when the spec has no demonstrator, or when the groups cannot be filled
    in ``MAX_WAVES`` waves (a demonstrator that fails there)."""
    if spec.demonstrator is None:
        raise UsageError(f"{spec.name!r} has no site demonstrator (the scripted base policy's suites have one; a "
                         "learned base policy's latent space has none): use bank source 'base'")
    total = sum(need.values())
    policy, s = spec.policy, spec.policy.shapes
    out = bank_lib.create(max(total + room, 1) * spec.horizon, s.token_shape, s.action_shape, s.instruction_dim,
                          max(total + room, 1), num_tasks=spec.num_task_ids, seed=seed)
    if total == 0:
        return out
    n = int(wave_envs or wave_size(need))
    env = spec.make_env(n)
    run = jax.jit(lambda rng: run_episodes(env, policy, _controller(spec.demonstrator, n), None, n, spec.horizon,
                                           rng))
    append = jax.jit(append_episodes, static_argnums=2, donate_argnums=0)
    missing = dict(need)
    for wave in range(MAX_WAVES):
        episodes = run(jax.random.fold_in(jax.random.key(seed + DEMO_STREAM), wave))
        ok = np.asarray(episodes.success & episodes.finished)
        task, site = np.asarray(episodes.task_id), np.asarray(episodes.site)
        admit = np.zeros(n, bool)
        for e in np.flatnonzero(ok):
            group = (int(task[e]), int(site[e]))
            if missing.get(group, 0) > 0:
                missing[group] -= 1
                admit[e] = True
        out = append(out, episodes, policy, jnp.asarray(admit))
        left = sum(missing.values())
        if bar is not None:
            bar.update(int(admit.sum()))
            bar.set_postfix(wave=wave + 1, succeeded=f"{100 * ok.mean():.0f}%")
        if log is not None:
            log(f"demonstrations: wave {wave + 1}, {total - left}/{total} stored "
                f"({100 * ok.mean():.0f}% of the wave succeeded)")
        if left == 0:
            return out
    short = {g: c for g, c in missing.items() if c}
    raise UsageError(f"the demonstrator filled {total - sum(short.values())} of {total} demonstrations in "
                     f"{MAX_WAVES} waves of {n}; {len(short)} (task, site) groups are short, e.g. {next(iter(short))}")


def counts(bank_: bank_lib.ExperienceBank) -> dict:
    """{(task, site): stored rollouts} of a bank (host)."""
    valid = np.asarray(bank_.rollout_valid)
    pairs = zip(np.asarray(bank_.rollout_task)[valid].tolist(), np.asarray(bank_.rollout_site)[valid].tolist())
    out: dict = {}
    for pair in pairs:
        out[pair] = out.get(pair, 0) + 1
    return out

