"""Frozen controllers for ``collect.run_episodes``: the base policy, kNN-RAG, the ResAct-style baseline and EFN
(paper Sec. 4, App. B.4), and one controller that switches between them on a traced index.

A controller maps ``(env_state, base_latent [E, T_a, D_a], memory, rng) -> (executed_latent, memory, EvalInfo)``.
Every controller here carries the same ``memory`` (ResAct's previous frame and action, ``initial_memory``) and
returns the same ``EvalInfo``, so any of them can be a branch of ``switch``: one compiled MJX rollout then serves
every method. ``env_state.obs`` are the frozen tokens [E, L, C] and ``env_state.info["task_id"]`` the task ids.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from efn_jax.act import act, resact_act, residual_of
from efn_jax.bank import ExperienceBank
from efn_jax.config import EFNConfig
from efn_jax.keys import mean_max_key
from efn_jax.networks import Context, base_action, uses_transition
from efn_jax.retrieval import RetrievalConfig, Retrieved, retrieve


class EvalInfo(NamedTuple):
    """What a controller did at one decision, per env (stacked [T, E, ...] by ``run_episodes``)."""

    executed: jax.Array  # [E, T_a, D_a] float32 the latent action sent to decode
    row: jax.Array  # [E] int32 retrieved bank row (0 when none / not a retrieval method)
    successor: jax.Array  # [E] int32 its successor row (0 when none)
    prob: jax.Array  # [E] float32 retrieval probability of the row
    valid: jax.Array  # [E] bool: a row was retrieved


class Memory(NamedTuple):
    """The controllers' carry: ResAct's (F_{t-1}, a_{t-1}) and whether a decision was taken yet."""

    prev_tokens: jax.Array  # [E, L, C] float32
    prev_action: jax.Array  # [E, T_a, D_a] float32
    started: jax.Array  # [] bool


def initial_memory(config: EFNConfig, num_envs: int) -> Memory:
    s = config.shapes
    return Memory(jnp.zeros((num_envs,) + s.token_shape, jnp.float32),
                  jnp.zeros((num_envs,) + s.action_shape, jnp.float32), jnp.zeros((), bool))


def _info(executed, found: Retrieved | None = None) -> EvalInfo:
    e = executed.shape[0]
    if found is None:
        zero_i = jnp.zeros((e,), jnp.int32)
        return EvalInfo(executed.astype(jnp.float32), zero_i, zero_i, jnp.zeros((e,), jnp.float32),
                        jnp.zeros((e,), bool))
    return EvalInfo(executed.astype(jnp.float32), found.row.astype(jnp.int32), found.successor.astype(jnp.int32),
                    found.prob.astype(jnp.float32), found.valid.astype(bool))


def _instructions(policy, env_state):
    return jax.vmap(policy.instruction)(env_state.info["task_id"])


def _site(env_state):
    """Each env's deployment site, which retrieval keeps to (None for an env without sites: every rollout)."""
    return env_state.info.get("site")


def base() -> Callable:
    """The frozen base policy: executes a0_t unchanged."""

    def control(env_state, base_latent, memory, rng):
        return jnp.asarray(base_latent, jnp.float32), memory, _info(base_latent)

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
        executed, found = knn_rag_action(bank, env_state.obs, base_latent, _instructions(policy, env_state), rng,
                                         config, _site(env_state))
        return executed, memory, _info(executed, found)

    return control


def efn(policy, config: EFNConfig, params, bank: ExperienceBank,
        retrieval_temperature: float | None = None) -> Callable:
    """EFN frozen: ``efn_jax.act(..., deterministic=True)`` (argmax retrieval, or a retrieval sample at
    ``retrieval_temperature``; the squashed-mean residual)."""

    def control(env_state, base_latent, memory, rng):
        executed, info = act(params, bank, env_state.obs, base_latent, _instructions(policy, env_state), rng, config,
                             deterministic=True, retrieval_temperature=retrieval_temperature, site=_site(env_state))
        return executed, memory, _info(executed, info)

    return control


def efn_current_frame(policy, config: EFNConfig, params) -> Callable:
    """EFN frozen, with its retrieved context replaced by the current frame and base action (F-hat = F_t,
    a-hat = a0_t, and F-hat+ = F_t for the "transition" context): what the actor does without experience (a row of
    ``efn_jax.dependence``'s table)."""

    def control(env_state, base_latent, memory, rng):
        tokens, base_latent = env_state.obs, jnp.asarray(base_latent, jnp.float32)
        ctx = Context(tokens, base_action(base_latent, config), tokens, base_latent)
        if uses_transition(config):
            ctx = ctx._replace(ret_next_tokens=tokens, instruction=_instructions(policy, env_state))
        executed = ctx.base_action + residual_of(params, ctx, config)
        return executed, memory, _info(executed)

    return control


def resact(config: EFNConfig, params) -> Callable:
    """The ResAct-style residual (``method.use_retrieval=False``, App. B.4) frozen: its inputs are the frame
    difference F_t - F_{t-1} and the previous executed action, which start as (F_t, a0_t) as in training."""

    def control(env_state, base_latent, memory, rng):
        tokens, base_latent = env_state.obs, jnp.asarray(base_latent, jnp.float32)
        prev_tokens = jnp.where(memory.started, memory.prev_tokens, tokens)
        prev_action = jnp.where(memory.started, memory.prev_action, base_latent)
        executed = resact_act(params, tokens, base_latent, prev_tokens, prev_action, config)
        return executed, Memory(tokens, executed, jnp.ones((), bool)), _info(executed)

    return control


def frozen(policy, config: EFNConfig, params, bank: ExperienceBank) -> Callable:
    """The frozen controller of a trained policy: ``efn`` for EFN, ``resact`` for a ResAct-style one."""
    return efn(policy, config, params, bank) if config.method.use_retrieval else resact(config, params)


def switch(branches: Sequence[Callable], index) -> Callable:
    """One controller that runs ``branches[index]`` (``index`` a traced int32; ``lax.switch``)."""

    def control(env_state, base_latent, memory, rng):
        def run(branch):
            return lambda m: branch(env_state, base_latent, m, rng)

        return jax.lax.switch(index, [run(b) for b in branches], memory)

    return control
