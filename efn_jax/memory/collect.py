"""Vectorized episode collection: one episode per env, with any controller, recorded for the bank.

Used for the offline bank (the frozen base policy), for evaluation and for live bank growth (EFN, kNN-RAG, ...;
``efn_jax.learning.controllers``). A controller maps ``(env_state, base_latent, memory, rng) -> (executed_latent,
memory, info)``; ``memory`` is the controller's own carry (e.g. ResAct's previous frame and action).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from efn_jax.memory import bank as bank_lib
from efn_jax.memory.bank import ExperienceBank


class Episodes(NamedTuple):
    """The first episode of each env. Row t < ``steps`` of ``tokens``/``base_actions`` is decision step t."""

    tokens: jax.Array | None  # [E, T, L, C] frames before each decision (None when not recorded)
    base_actions: jax.Array | None  # [E, T, T_a, D_a] the base policy's latent action at each frame
    success: jax.Array  # [E] bool
    steps: jax.Array  # [E] int32 decisions taken (blank warm-up excluded by the env)
    finished: jax.Array  # [E] bool: the episode ended within the collected steps
    task_id: jax.Array  # [E] int32
    info: Any  # per-step controller info, [T, E, ...] (or None)
    progress: jax.Array | None = None  # [E] float32: the most of its present sub-goals met at once, in [0, 1]
    executed: jax.Array | None = None  # [E, T, T_a, D_a] the latent action the controller executed (if recorded)
    site: jax.Array | None = None  # [E] int32 the episode's deployment site (``info['site']``; 0 without one)

    def near_success(self) -> jax.Array:
        """[E] bool: failed, but at some step had sub-goals met (an object resting in its region): App. C.1's
        "near-successful" rollouts, e.g. a long task whose first stage was done, or a placement never released."""
        return self.finished & ~self.success & (self.progress > 0)


def run_episodes(env, policy, controller: Callable, memory, num_envs: int, num_steps: int, rng,
                 record: bool = True, prepare: Callable | None = None) -> Episodes:
    """Runs ``num_steps`` decisions on ``num_envs`` auto-resetting envs (``env.reset`` takes one key, as
    ``envs.make_batched`` envs do) and keeps each env's first episode. ``prepare(env_state, memory, rng) -> memory``
    runs once on the first frames, before the first decision (a controller's per-episode set-up)."""
    reset_rng, rng = jax.random.split(rng)
    carry = start_episodes(env, memory, num_envs, reset_rng, prepare)
    carry, out = step_episodes(env, policy, controller, num_envs, carry, jax.random.split(rng, num_steps), record)
    return finish_episodes(carry, out, num_steps, record)


def start_episodes(env, memory, num_envs: int, reset_rng, prepare: Callable | None = None) -> tuple:
    """The carry of ``step_episodes`` at the first frames: (env state, memory, finished, success, steps, progress,
    the first frames' task ids and sites)."""
    env_state = env.reset(reset_rng)
    task_id = env_state.info["task_id"]
    if prepare is not None:  # its own key: the episodes' keys are those of a run without it
        memory = prepare(env_state, memory, jax.random.fold_in(reset_rng, 1))
    site = env_state.info.get("site", jnp.zeros_like(task_id)).astype(jnp.int32)
    zeros = lambda dtype: jnp.zeros(num_envs, dtype)
    return env_state, memory, zeros(bool), zeros(bool), zeros(jnp.int32), zeros(jnp.float32), task_id, site


def step_episodes(env, policy, controller: Callable, num_envs: int, carry: tuple, keys, record: bool = True):
    """One decision per key of ``keys`` on the carry of ``start_episodes``: (carry, (frames [T, E, ...] or None,
    controller info [T, E, ...])). A run may take its steps in several calls (``run_episodes_chunked``)."""
    *state, task_id, site = carry

    def step(carry, step_rng):
        env_state, memory, finished, success, steps, progress = carry
        base_rng, ctrl_rng = jax.random.split(step_rng)
        base = jax.vmap(policy.latent_action)(env_state, jax.random.split(base_rng, num_envs))
        executed, memory, info = controller(env_state, base, memory, ctrl_rng)
        next_state = env.step(env_state, jax.vmap(policy.decode)(executed))
        done = next_state.done.astype(bool) & ~finished
        success = jnp.where(done, next_state.info["last_success"].astype(bool), success)
        steps = jnp.where(done, next_state.info["last_steps"].astype(jnp.int32), steps)
        # the wrapper's metrics describe the step just taken, also when it ended the episode
        progress = jnp.where(finished, progress, jnp.maximum(progress, next_state.metrics["subgoals"]))
        frame = (env_state.obs, base, executed) if record else None
        return (next_state, memory, finished | done, success, steps, progress), (frame, info)

    state, out = jax.lax.scan(step, tuple(state), keys)
    return (*state, task_id, site), out


def finish_episodes(carry: tuple, out, num_steps: int, record: bool = True) -> Episodes:
    """The ``Episodes`` of a run of ``num_steps`` decisions: its last carry and its steps' outputs (time first)."""
    _, _, finished, success, steps, progress, task_id, site = carry
    frames, info = out
    steps = jnp.where(finished, steps, num_steps)
    tokens = base_actions = executed = None
    if record:
        tokens, base_actions, executed = (jnp.swapaxes(x, 0, 1) for x in frames)
    return Episodes(tokens, base_actions, success & finished, steps, finished, task_id, info, progress, executed,
                    site)


def run_episodes_chunked(env, policy, controller: Callable, memory, num_envs: int, num_steps: int, rng, chunk: int,
                         on_chunk: Callable[[int], None] | None = None) -> Episodes:
    """``run_episodes`` (recorded) from the host in compiled chunks of ``chunk`` decisions (a divisor of
    ``num_steps`` compiles one program), calling ``on_chunk(decisions)`` after each: the same episodes from the
    same keys (to the float rounding of other programs), with progress. Each call is jitted here."""
    reset_rng, rng = jax.random.split(rng)
    keys = jax.random.split(rng, num_steps)
    carry = jax.jit(lambda r: start_episodes(env, memory, num_envs, r))(reset_rng)
    steps = jax.jit(lambda c, k: step_episodes(env, policy, controller, num_envs, c, k), donate_argnums=0)
    outs = []
    for i in range(0, num_steps, chunk):
        carry, out = steps(carry, keys[i:i + chunk])
        outs.append(out)
        if on_chunk is not None:
            jax.block_until_ready(out)
            on_chunk(min(chunk, num_steps - i))
    joined = jax.jit(lambda outs: jax.tree.map(lambda *x: jnp.concatenate(x, axis=0), *outs))
    out = joined(outs)
    del outs
    return jax.jit(finish_episodes, static_argnums=(2, 3))(carry, out, num_steps, True)


def append_episodes_info(bank: ExperienceBank, episodes: Episodes, instructions, success=None, admit=None):
    """Offers every recorded episode (``admit`` [E] bool selects) to the bank, one rollout each, with its frames, base
    and executed latent actions, task, site and ``success`` (default: the env's flag). Returns (bank, admitted [E])."""
    t = min(episodes.tokens.shape[1], bank.slot_len)
    bank, admitted, _ = bank_lib.append_rollouts_info(
        bank, episodes.tokens[:, :t], episodes.base_actions[:, :t], instructions,
        episodes.success if success is None else success, episodes.task_id, jnp.minimum(episodes.steps, t),
        admit=admit, executed=episodes.executed[:, :t], sites=episodes.site)
    return bank, admitted


def append_episodes(bank: ExperienceBank, episodes: Episodes, policy, admit=None) -> ExperienceBank:
    """Appends every recorded episode (``admit`` [E] bool selects) to the bank, one rollout each."""
    instructions = jax.vmap(policy.instruction)(episodes.task_id)
    return append_episodes_info(bank, episodes, instructions, admit=admit)[0]
