"""Batched rollouts of an env's frozen base policy alone: its success per episode (bench/base_success.py, the BC
trainer's manifest) and the frames of its episodes (the BC trainer's demonstrations); suites side by side in
processes (``in_processes``).

    out = rollout.base_outcomes(envs.make("spatial", base="bc"), episodes=1024, num_envs=256, seed=1000)
    out["success"], out["steps"], out["task"]          # one entry per episode
"""
from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import os

import jax
import jax.numpy as jnp
import numpy as np


def make_runner(env, chunk: int, record=None):
    """Jitted (reset(keys), run(state, key, t0)) for a batched rollout of ``env.base_policy``.

    ``run`` advances every env by ``chunk`` decisions and returns (state, (done [chunk, B], success [chunk, B],
    recorded)), where ``recorded`` is ``record(state, action)`` of the state each decision was taken in (None when
    ``record`` is None). Every call builds new programs: pass one runner to ``base_outcomes`` for all the batches of
    an env, and they compile once."""
    policy = env.base_policy

    def one(state, key):
        keys = jax.random.split(key, state.done.shape[0])
        action = jax.vmap(policy.control)(state, keys)
        frame = None if record is None else jax.vmap(record)(state, action)
        nstate = jax.vmap(env.step)(state, action)
        return nstate, (nstate.done > 0.5, nstate.info["success"], frame)

    def run(state, key, t0):
        keys = jax.vmap(lambda t: jax.random.fold_in(key, t))(t0 + jnp.arange(chunk))
        return jax.lax.scan(one, state, keys)

    return jax.jit(jax.vmap(env.reset)), jax.jit(run)


def base_outcomes(env, episodes: int, num_envs: int, seed: int, chunk: int = 10, record=None, runner=None) -> dict:
    """Runs ``episodes`` episodes of the base policy (batches of ``num_envs``, each env's first episode only) ->
    ``{"task", "success", "steps"}`` lists (steps: decisions to the episode's end), and with ``record`` also
    ``"frames"``: per batch, the recorded frames [T, B, ...] with ``"alive"`` [T, B] (the episode had not ended
    before that decision). ``runner``: ``make_runner(env, chunk, record)`` built before (its compile is reused)."""
    reset, run = runner or make_runner(env, chunk, record)
    horizon = int(np.max(env.task_table.horizon[env.task_ids]))
    out = dict(task=[], success=[], steps=[], frames=[], alive=[])
    key = jax.random.key(seed)
    for b in range(math.ceil(episodes / num_envs)):
        k_reset, k_run = jax.random.split(jax.random.fold_in(key, b))
        n = min(num_envs, episodes - b * num_envs)
        state = reset(jax.random.split(k_reset, num_envs))
        first = np.full(num_envs, -1)
        succ = np.zeros(num_envs, bool)
        task = np.asarray(state.info["task_id"])
        frames, alive = [], []
        for t0 in range(0, horizon, chunk):
            state, (done, ok, frame) = run(state, k_run, t0)
            done, ok = np.asarray(done), np.asarray(ok)
            for i in range(done.shape[0]):
                alive.append(first < 0)
                new = done[i] & (first < 0)
                first[new] = t0 + i + 1
                succ[new] = ok[i][new]
            if record is not None:
                frames.append(jax.tree.map(np.asarray, frame))
            if np.all(first >= 0):
                break
        out["task"] += task[:n].tolist()
        out["success"] += succ[:n].tolist()
        out["steps"] += first[:n].tolist()
        if record is not None:
            cat = jax.tree.map(lambda *xs: np.concatenate(xs)[:, :n], *frames)
            out["frames"].append(cat)
            out["alive"].append(np.stack(alive)[:, :n])
    if record is None:
        del out["frames"], out["alive"]
    return out


def in_processes(fn, jobs: list, workers: int) -> list:
    """``[fn(*job) for job in jobs]``, up to ``workers`` jobs at a time, each in its own process (spawned, so each
    compiles the very programs a serial run compiles: the results are the same bit for bit). On a 2-core CPU one MJX
    rollout already keeps about 1.4 cores busy, so two side by side gain less than twice. Jobs start in the order
    given: put the longest first."""
    if workers <= 1 or len(jobs) <= 1:
        return [fn(*job) for job in jobs]
    with concurrent.futures.ProcessPoolExecutor(min(workers, len(jobs)),
                                                mp_context=multiprocessing.get_context("spawn")) as pool:
        return [f.result() for f in [pool.submit(fn, *job) for job in jobs]]


def default_workers(jobs: int) -> int:
    """Processes for ``jobs`` rollouts side by side: one per core on the CPU (at most one per job), one on an
    accelerator (whose memory a process takes)."""
    return min(os.cpu_count() or 1, jobs) if jax.default_backend() == "cpu" else 1
