"""The ResAct-style residual (App. B.4): no retrieval; its networks read the frame difference F_t - F_{t-1} and the
previous executed action a_{t-1} in the slots where EFN reads the retrieved row (with ``method.state_inputs`` also
f_prop and e(l)). Its frozen controller carries (F_{t-1}, a_{t-1}) from decision to decision (``PreviousStep``)."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from efn_jax.config.learners import RESACT
from efn_jax.learners.base import Learner, state_instruction
from efn_jax.learning import controllers
from efn_jax.learning.act import residual_of
from efn_jax.learning.networks import Context, base_action


class PreviousStep(NamedTuple):
    """The frozen controller's carry: (F_{t-1}, a_{t-1}) and whether a decision was taken yet."""

    prev_tokens: jax.Array  # [E, L, C] float32
    prev_action: jax.Array  # [E, T_a, D_a] float32
    started: jax.Array  # [] bool


def initial_memory(config, num_envs: int) -> PreviousStep:
    """The carry before the first decision (``started`` False: the first decision reads F_t and a0_t)."""
    s = config.shapes
    return PreviousStep(jnp.zeros((num_envs,) + s.token_shape, jnp.float32),
                  jnp.zeros((num_envs,) + s.action_shape, jnp.float32), jnp.zeros((), bool))


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None) -> Context:
    """s_t^ResAct: F_t, a0_t, F_t - F_{t-1} and a_{t-1} (``bank`` and ``rows`` unused)."""
    return Context(tokens, base_action(latent_action, config), tokens - prev_tokens, prev_action, None,
                   state_instruction(config, tokens, instruction))


def act(params, tokens, latent_action, prev_tokens, prev_action, config, instruction=None):
    """One frozen decision: a0 + scale*tanh(mu(F_t, a0_t, F_t - F_{t-1}, a_{t-1}[, f_prop, e(l)])). Before an
    episode's first decision pass F_{t-1} = F_t and a_{t-1} = a0_t, as training does."""
    ctx = context(config, None, tokens, latent_action, None, prev_tokens, prev_action, instruction=instruction)
    return ctx.base_action + residual_of(params, ctx, config)


def controller(config, params, policy=None):
    """The frozen residual as a controller over a ``PreviousStep`` (``initial_memory``); ``policy`` gives the
    instruction where ``method.state_inputs`` reads it."""
    if config.method.inputs.state and policy is None:
        raise ValueError("a ResAct policy with state_inputs reads the instruction: pass the base policy")

    def control(env_state, base_latent, memory: PreviousStep, rng):
        tokens, base_latent = env_state.obs, jnp.asarray(base_latent, jnp.float32)
        prev_tokens = jnp.where(memory.started, memory.prev_tokens, tokens)
        prev_action = jnp.where(memory.started, memory.prev_action, base_latent)
        instruction = controllers.instructions(policy, env_state) if config.method.inputs.state else None
        executed = act(params, tokens, base_latent, prev_tokens, prev_action, config, instruction)
        return executed, PreviousStep(tokens, executed, jnp.ones((), bool)), controllers.eval_info(executed)

    return control


LEARNER = Learner(RESACT, context=context, memory=initial_memory,
                  frozen=lambda policy, config, params, bank: controller(config, params, policy))
