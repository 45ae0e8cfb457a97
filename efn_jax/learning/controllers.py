"""Frozen controllers for ``collect.run_episodes``: the base policy, kNN-RAG and EFN (the baselines of App. B.4 have
theirs in ``efn_jax.learners``), and one controller that switches between them on a traced index.

A controller maps ``(env_state, base_latent [E, T_a, D_a], memory, rng) -> (executed_latent, memory, EvalInfo)``;
``memory`` is its own carry from decision to decision (None for the controllers here, which keep none; ResAct's
previous frame and action, GC-TTT's adapted heads). Every controller returns the same ``EvalInfo``, so any of them
can be a branch of ``switch``: one compiled MJX rollout then serves every method. A controller may come with a
``prepare(env_state, memory, rng) -> memory`` that runs once on the first frames before the episodes start (GC-TTT's
test-time adaptation); a ``Branch`` holds a controller, its prepare and its initial memory, and ``switch_branches``
makes one controller, prepare and memory of several. ``env_state.obs`` are the frozen tokens [E, L, C] and
``env_state.info["task_id"]`` the task ids.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from efn_jax.config import EFNConfig, RetrievalConfig
from efn_jax.learning.act import act, residual_of
from efn_jax.learning.networks import Context, base_action, uses_correction, uses_transition
from efn_jax.memory.bank import ExperienceBank
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.retrieval import Retrieved, retrieve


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


class Branch(NamedTuple):
    """A controller of ``switch_branches``: the controller, the ``prepare`` it runs before the episodes (None: none)
    and its initial memory (None: it keeps none)."""

    control: Callable
    prepare: Callable | None = None
    memory: Any = None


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
    actor does without experience (a row of ``efn_jax.evaluation.dependence``'s table)."""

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
    """One controller that runs ``branches[index]`` (``index`` a traced int32; ``lax.switch``). Its memory is the tuple
    of every branch's own, and each branch reads and writes its own entry alone."""

    def control(env_state, base_latent, memory, rng):
        def run(i, branch):
            def step(memories):
                executed, own, info = branch(env_state, base_latent, memories[i], rng)
                return executed, memories[:i] + (own,) + memories[i + 1:], info

            return step

        return jax.lax.switch(index, [run(i, b) for i, b in enumerate(branches)], tuple(memory))

    return control


def switch_prepare(prepares: Sequence[Callable | None], index) -> Callable | None:
    """The ``prepare`` of ``switch(branches, index)``: ``prepares[index]`` on that branch's memory (None: its memory
    unchanged); None when no branch prepares."""
    if all(p is None for p in prepares):
        return None

    def run(i, prepare, env_state, rng):
        def step(memories):
            own = memories[i] if prepare is None else prepare(env_state, memories[i], rng)
            return memories[:i] + (own,) + memories[i + 1:]

        return step

    def prepare(env_state, memory, rng):
        return jax.lax.switch(index, [run(i, p, env_state, rng) for i, p in enumerate(prepares)], tuple(memory))

    return prepare


def switch_branches(branches: Sequence[Branch], index) -> tuple[Callable, Callable | None, tuple]:
    """(controller, prepare, initial memory) that run ``branches[index]`` (``switch``, ``switch_prepare``)."""
    return (switch([b.control for b in branches], index), switch_prepare([b.prepare for b in branches], index),
            tuple(b.memory for b in branches))
