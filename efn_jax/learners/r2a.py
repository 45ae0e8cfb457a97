"""The R2A-style residual (App. B.4): its actor and critic read App. B.4's state [f_vis, f_prop, e(l)] and a
retrieval context u_t they compute themselves over the bank's rows (``efn_jax.r2a``: the model)."""
from __future__ import annotations

import jax.numpy as jnp

from efn_jax import controllers
from efn_jax import r2a as r2a_model
from efn_jax.act import residual_of
from efn_jax.learners.base import Learner, state_instruction
from efn_jax.networks import Context, base_action


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None) -> Context:
    """The state with the bank rows u_t attends over (``memory``, an ``r2a.Memory``: built from ``bank`` when None),
    restricted to ``site`` (``rows`` unused)."""
    memory = r2a_model.memory(bank, config.method.proprio_tokens) if memory is None else memory
    return Context(tokens, base_action(latent_action, config), None, None, None,
                   state_instruction(config, tokens, instruction), memory, site)


def frozen(policy, config, params, bank):
    """The residual frozen, its retrieval on: u_t over ``bank`` (the rows' features built once per rollout; each
    env keeps to its site), a0 + scale*tanh(mu(s_t, u_t))."""
    rows = r2a_model.memory(bank, config.method.proprio_tokens)

    def control(env_state, base_latent, memory, rng):
        ctx = context(config, bank, env_state.obs, jnp.asarray(base_latent, jnp.float32), None,
                      instruction=controllers.instructions(policy, env_state), memory=rows,
                      site=controllers.env_site(env_state))
        executed = ctx.base_action + residual_of(params, ctx, config)
        return executed, memory, controllers.eval_info(executed)

    return control


LEARNER = Learner(name="r2a", style="R2A-style", train_flag="--method r2a", context=context,
                  frozen=frozen)
