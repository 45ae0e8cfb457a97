"""The end of a finished training run: the final evaluation (the trained policy frozen against the frozen base
policy on the same reset keys), eval.json, and the exported policy (``efn_jax.running.checkpoint.export_policy``)
with the bank its learner exports."""
from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp

from efn_jax import learners
from efn_jax.config import EFNConfig
from efn_jax.interface import EnvSpec
from efn_jax.learning import controllers
from efn_jax.learning.controllers import Branch
from efn_jax.memory.collect import run_episodes
from efn_jax.metrics import gap_outside_intervals, summarize
from efn_jax.running import checkpoint, rundir
from efn_jax.running.atomic import write_json

EVAL_STREAM = 20_000  # seed offset of the final evaluation's keys


def final_evaluation(config: EFNConfig, spec: EnvSpec, bank, params, episodes: int, seed: int) -> dict:
    """The trained policy (frozen, deterministic: its learner's frozen controller) and the frozen base policy on the
    same reset keys, one episode per env; one compiled rollout serves both. The trained policy's row is
    ``learners.TRAINED`` whichever learner trained it."""
    env = spec.make_env(episodes)
    learner = learners.of(config)

    def rollout(params, bank, rng, index):
        branches = [Branch(controllers.base()), learner.frozen_branch(spec.policy, config, params, bank, episodes)]
        control, _, memory = controllers.switch_branches(branches, index)
        return run_episodes(env, spec.policy, control, memory, episodes, spec.horizon, rng, record=False)

    run = jax.jit(rollout)
    rng = jax.random.key(seed + EVAL_STREAM)
    results = {}
    for name, index in ((learners.TRAINED, 1), ("base", 0)):
        eps = run(params, bank, rng, jnp.int32(index))
        results[name] = summarize(eps.success, eps.steps, eps.finished)
    results["efn_beats_base"] = gap_outside_intervals(results[learners.TRAINED], results["base"])
    return results


def finish(config: EFNConfig, spec: EnvSpec, loop, bank, run_dir: str, summary: dict, wall: dict,
           started: float) -> dict:
    """The final evaluation of a finished run's ``loop``, eval.json (the evaluation, ``summary`` and the ``wall``
    times, the total since ``started``) and the exported policy under ``<run_dir>/policy``; returns eval.json's
    contents."""
    t_eval = time.time()
    params = jax.device_get(loop.carry.train.actor_params)  # off the mesh: evaluation runs on one device
    if loop.grow_fn is not None:  # evaluated and exported with the experience it gathered
        bank = loop.bank
    if config.train.eval_episodes:
        results = final_evaluation(config, spec, bank, params, config.train.eval_episodes, config.train.seed)
    else:
        results = dict(skipped="eval_episodes 0")
    wall.update(eval_s=round(time.time() - t_eval, 1))
    export_bank = learners.of(config).export_bank
    if export_bank is not None:  # a learner that exports its own bank (GC-TTT: the replay D it adapts on)
        t_replay = time.time()
        bank = export_bank(config, spec, bank, params)
        wall["replay_s"] = round(time.time() - t_replay, 1)
    wall["total_s"] = round(time.time() - started, 1)
    results.update(summary, wall=wall)
    write_json(os.path.join(run_dir, rundir.EVAL), results)
    checkpoint.export_policy(os.path.join(run_dir, rundir.POLICY), params, config, bank, overwrite=True)
    return results
