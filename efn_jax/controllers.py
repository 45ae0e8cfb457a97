"""Frozen controllers for ``collect.run_episodes``: the base policy, kNN-RAG and EFN (the baselines of App. B.4 have
theirs in ``efn_jax.learners``), and one controller that switches between them on a traced index.

A controller maps ``(env_state, base_latent [E, T_a, D_a], memory, rng) -> (executed_latent, memory, EvalInfo)``.
Every controller here carries the same ``memory`` (ResAct's previous frame and action, GC-TTT's adapted heads;
``initial_memory``) and returns the same ``EvalInfo``, so any of them can be a branch of ``switch``: one compiled
MJX rollout then serves every method. A controller may come with a ``prepare(env_state, memory, rng) -> memory``
that runs once on the first frames before the episodes start (GC-TTT's test-time adaptation; ``switch_prepare``).
``env_state.obs`` are the frozen tokens [E, L, C] and ``env_state.info["task_id"]`` the task ids.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from efn_jax import gcttt as gcttt_lib
from efn_jax.act import act, residual_of
from efn_jax.bank import ExperienceBank
from efn_jax.config import EFNConfig, RetrievalConfig
from efn_jax.keys import mean_max_key
from efn_jax.networks import Context, base_action, uses_correction, uses_transition
from efn_jax.retrieval import Retrieved, retrieve


class EvalInfo(NamedTuple):
    """What a controller did at one decision, per env (stacked [T, E, ...] by ``run_episodes``)."""

    executed: jax.Array  # [E, T_a, D_a] float32 the latent action sent to decode
    row: jax.Array  # [E] int32 retrieved bank row (0 when none / not a retrieval method)
    successor: jax.Array  # [E] int32 its successor row (0 when none)
    prob: jax.Array  # [E] float32 retrieval probability of the row
    valid: jax.Array  # [E] bool: a row was retrieved
    # [E] float32 cos of the current and the retrieved frame's token of the target's relation to the gripper (NaN
    # where no row was retrieved; None where the env names no such token: ``with_relation``)
    relation: jax.Array | None = None


class Memory(NamedTuple):
    """The controllers' carry: ResAct's (F_{t-1}, a_{t-1}), whether a decision was taken yet, and GC-TTT's head of
    each env adapted for its episode (None where no GC-TTT policy runs)."""

    prev_tokens: jax.Array  # [E, L, C] float32
    prev_action: jax.Array  # [E, T_a, D_a] float32
    started: jax.Array  # [] bool
    adapted: Any = None  # {name: {kernel, bias}} of networks.HEAD_LAYERS, each with a leading axis E


def initial_memory(config: EFNConfig, num_envs: int, adapted_params=None) -> Memory:
    """The carry before the first decision; with ``adapted_params`` (an actor whose output head each env adapts:
    ``Learner.adapted_params``) room for the adapted heads, filled with its pre-trained head."""
    s = config.shapes
    adapted = None
    if adapted_params is not None:
        adapted = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), gcttt_lib.head(adapted_params))
    return Memory(jnp.zeros((num_envs,) + s.token_shape, jnp.float32),
                  jnp.zeros((num_envs,) + s.action_shape, jnp.float32), jnp.zeros((), bool), adapted)


def eval_info(executed, found: Retrieved | None = None) -> EvalInfo:
    """The ``EvalInfo`` of a decision that executed ``executed`` (with the row ``found`` where it retrieved one)."""
    e = executed.shape[0]
    if found is None:
        zero_i = jnp.zeros((e,), jnp.int32)
        return EvalInfo(executed.astype(jnp.float32), zero_i, zero_i, jnp.zeros((e,), jnp.float32),
                        jnp.zeros((e,), bool))
    return EvalInfo(executed.astype(jnp.float32), found.row.astype(jnp.int32), found.successor.astype(jnp.int32),
                    found.prob.astype(jnp.float32), found.valid.astype(bool))


def instructions(policy, env_state):
    """e(l) [E, D_l] of each env's task."""
    return jax.vmap(policy.instruction)(env_state.info["task_id"])


def env_site(env_state):
    """Each env's deployment site, which retrieval keeps to (None for an env without sites: every rollout)."""
    return env_state.info.get("site")


def base() -> Callable:
    """The frozen base policy: executes a0_t unchanged."""

    def control(env_state, base_latent, memory, rng):
        return jnp.asarray(base_latent, jnp.float32), memory, eval_info(base_latent)

    return control


def knn_rag_action(bank: ExperienceBank, tokens, base_latent, instruction, rng, config: RetrievalConfig, site=None):
    """kNN-RAG (App. B.4): the single nearest bank step by cosine of the mean-max keys (EFN's keys and instruction
    filter, the stand-in for the paper's joint visual-language key; argmax; of the env's ``site``), whose latent
    action, as executed there, is executed again exactly; the base action where there is no candidate. Returns
    (executed, Retrieved).

    The efficiency prior is off: App. B.4 selects the nearest neighbour by cosine alone. Copying is brittle here
    as in the paper: an episode that drifts off the stored states retrieves the same early step again and again
    and stalls until the horizon."""
    config = dataclasses.replace(config, use_efficiency_prior=False)
    found = retrieve(bank, mean_max_key(tokens), instruction, rng, config, deterministic=True, site=site)
    executed = jnp.where(found.valid[..., None, None], bank.executed[found.row],
                         jnp.asarray(base_latent, jnp.float32))
    return executed, found


def knn_rag(policy, bank: ExperienceBank, config: RetrievalConfig) -> Callable:
    def control(env_state, base_latent, memory, rng):
        executed, found = knn_rag_action(bank, env_state.obs, base_latent, instructions(policy, env_state), rng,
                                         config, env_site(env_state))
        return executed, memory, eval_info(executed, found)

    return control


def efn(policy, config: EFNConfig, params, bank: ExperienceBank,
        retrieval_temperature: float | None = None) -> Callable:
    """EFN frozen: ``efn_jax.act(..., deterministic=True)`` (argmax retrieval, or a retrieval sample at
    ``retrieval_temperature``; the squashed-mean residual)."""

    def control(env_state, base_latent, memory, rng):
        executed, info = act(params, bank, env_state.obs, base_latent, instructions(policy, env_state), rng, config,
                             deterministic=True, retrieval_temperature=retrieval_temperature, site=env_site(env_state))
        return executed, memory, eval_info(executed, info)

    return control


def current_frame_context(config: EFNConfig, tokens, base_latent, instruction) -> Context:
    """The actor's context with the current frame and base action as its retrieved experience (F-hat = F_t,
    a-hat = a0_t, and F-hat+ = F_t for the "transition" context; no correction, nothing to copy)."""
    base_latent = jnp.asarray(base_latent, jnp.float32)
    ctx = Context(tokens, base_action(base_latent, config), tokens, base_latent)
    if uses_transition(config):
        ctx = ctx._replace(ret_next_tokens=tokens, instruction=instruction)
    if uses_correction(config) or config.method.copy_path:
        ctx = ctx._replace(ret_correction=jnp.zeros_like(base_latent))
    if config.method.copy_path:
        ctx = ctx._replace(copy_weight=jnp.zeros(base_latent.shape[:-2], jnp.float32))
    return ctx


def efn_current_frame(policy, config: EFNConfig, params) -> Callable:
    """EFN frozen, with its retrieved context replaced by the current frame (``current_frame_context``): what the
    actor does without experience (a row of ``efn_jax.dependence``'s table)."""

    def control(env_state, base_latent, memory, rng):
        instruction = instructions(policy, env_state) if uses_transition(config) else None
        ctx = current_frame_context(config, env_state.obs, base_latent, instruction)
        executed = ctx.base_action + residual_of(params, ctx, config)
        return executed, memory, eval_info(executed)

    return control


def with_relation(controller: Callable, bank: ExperienceBank, relation_token: Callable) -> Callable:
    """``controller`` whose ``EvalInfo.relation`` reports how closely each retrieved step's relation to the task's
    target matches the current one: the cosine of the token ``relation_token(env_state)`` (one env's state ->
    int32 token index, e.g. the target object relative to the gripper) in the current frame and in the retrieved
    row's frame, NaN where nothing was retrieved."""

    def control(env_state, base_latent, memory, rng):
        executed, memory, info = controller(env_state, base_latent, memory, rng)
        index = jax.vmap(relation_token)(env_state)
        take = lambda tokens: jnp.take_along_axis(tokens, index[:, None, None], axis=1)[:, 0]
        cur, ret = take(env_state.obs.astype(jnp.float32)), take(bank.tokens[info.row].astype(jnp.float32))
        unit = lambda x: x / (jnp.linalg.norm(x, axis=-1, keepdims=True) + 1e-6)
        cos = jnp.sum(unit(cur) * unit(ret), axis=-1)
        return executed, memory, info._replace(relation=jnp.where(info.valid, cos, jnp.nan))

    return control


def switch(branches: Sequence[Callable], index) -> Callable:
    """One controller that runs ``branches[index]`` (``index`` a traced int32; ``lax.switch``)."""

    def control(env_state, base_latent, memory, rng):
        def run(branch):
            return lambda m: branch(env_state, base_latent, m, rng)

        return jax.lax.switch(index, [run(b) for b in branches], memory)

    return control


def switch_prepare(prepares: Sequence[Callable | None], index) -> Callable | None:
    """The ``prepare`` of ``switch(branches, index)``: ``prepares[index]`` (None: the memory unchanged); None when
    no branch prepares."""
    if all(p is None for p in prepares):
        return None
    keep = lambda env_state, memory, rng: memory
    branches = [keep if p is None else p for p in prepares]

    def prepare(env_state, memory, rng):
        return jax.lax.switch(index, [lambda m, p=p: p(env_state, m, rng) for p in branches], memory)

    return prepare
