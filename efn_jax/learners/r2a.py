"""The R2A-style retrieval context u_t (paper App. B.4, "R2A-style retrieval-augmented baseline"): an adapted
implementation of R2A (Goyal et al., 2022) for a residual on the frozen base policy, as the paper builds it.

    s_t  = [f_vis(o_t), f_prop(x_t), e(l)]                 the state embedding
    k_i  = f_key(s_i),  q_t = f_query(s_t)                  one small MLP: f_key and f_query share parameters
    i_1..i_K = the K stored bank steps of highest cos(q_t, k_i)
    s~_i = [s_i, a_i, r_i]                                  a neighbour's state, executed action and scalar reward
    alpha_j = softmax_j(q_t^T W_a s~_ij / sqrt(d)),   u_t = sum_j alpha_j W_v s~_ij     (single-head attention)

f_vis is the pooled visual embedding of the frozen tokens (the mean-max key of Eq. 1-2, which the bank stores for every
row), f_prop the tokens that encode the robot's own state (``config.method.proprio_tokens``), e(l) the rollout's
instruction embedding, a_i the latent action executed at the step and r_i the env's reward of that step (1 at the last
step of a successful rollout, else 0). ``Memory`` holds these frozen parts of every bank row; ``RetrievalContext`` holds
the learned ones. The actor and the twin critics each hold one (``efn_jax.learning.networks``) and recompute u_t with
their current parameters at every call: for every sampled transition, at t and at t+1, during training, and at every
decision of the frozen evaluation, over the bank as it stands (grown or not). The paper leaves open which loss trains
the shared key/query MLP; here each network's copy is trained by its own loss, through the attention logits (the top-K
choice itself passes no gradient).

The first layer of f_key is linear in [f_vis, f_prop] and e(l), so the bank's keys take the instruction part once
per rollout slot instead of once per row; the function is the same MLP over the concatenated s_i.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from efn_jax.config.learners import R2A
from efn_jax.learners.base import Learner, state_instruction
from efn_jax.learning import controllers
from efn_jax.learning.act import residual_of
from efn_jax.learning.networks import Context, base_action, proprio
from efn_jax.memory.keys import mean_max_key


class Memory(NamedTuple):
    """The bank's rows as R2A reads them: frozen features, no parameters (``memory``). As ``networks.Context.memory``
    it brings the network part that reads it (``features``)."""

    visual: jax.Array  # [N, C + P*C] float32: [f_vis, f_prop] of each row
    slot: jax.Array  # [N] int32: the row's rollout slot (its instruction is ``instructions[slot]``)
    instructions: jax.Array  # [R, D_l] float32: e(l) of each rollout slot
    actions: jax.Array  # [N, T_a * D_a] float32: the latent action executed at the row
    reward: jax.Array  # [N] float32: the env's reward of the row's step
    valid: jax.Array  # [N] bool: a stored step
    site: jax.Array  # [N] int32: the deployment site of the row's rollout

    def features(self, config, tokens, instruction, site=None):
        """u_t [..., width] of the frames ``tokens [..., L, C]`` and e(l) ``instruction`` over these rows, by the
        ``RetrievalContext`` this call makes inside the actor's or critic's ``nn.compact`` (which owns its
        parameters, under "retrieval_context")."""
        c = config.r2a
        return RetrievalContext(c.neighbours, c.key_dim, c.hidden, config.network.width, name="retrieval_context")(
            visual_state(tokens, config.method.proprio_tokens), instruction, self, site)


def visual_state(tokens, proprio_tokens) -> jax.Array:
    """[f_vis, f_prop] [..., C + P*C] of frames ``tokens [..., L, C]`` (f_vis: the mean-max key)."""
    return jnp.concatenate([mean_max_key(tokens), proprio(tokens, proprio_tokens)], axis=-1)


def step_reward(bank) -> jax.Array:
    """r_i [N] float32: the env's sparse reward of each stored step, 1 at the last step of a successful rollout."""
    last = bank.valid & (bank.successor < 0)
    success = bank.rollout_success[bank.row_slot(jnp.arange(bank.capacity))]
    return (last & success).astype(jnp.float32)


def memory(bank, proprio_tokens) -> Memory:
    """The frozen features of every row of ``bank`` (an ``ExperienceBank``); jittable."""
    rows = jnp.arange(bank.capacity)
    visual = jnp.concatenate([bank.keys.astype(jnp.float32), proprio(bank.tokens, proprio_tokens)], axis=-1)
    return Memory(visual=visual, slot=bank.row_slot(rows).astype(jnp.int32),
                  instructions=bank.rollout_instruction.astype(jnp.float32),
                  actions=bank.executed.reshape(bank.capacity, -1).astype(jnp.float32), reward=step_reward(bank),
                  valid=bank.valid, site=bank.rollout_site[bank.row_slot(rows)].astype(jnp.int32))


def dummy_memory(shapes, proprio_tokens, rows: int) -> Memory:
    """A zero ``Memory`` of ``rows`` valid rows in one slot, for initialising parameters (their shapes do not
    depend on the bank's size)."""
    c, p = shapes.token_dim, len(proprio_tokens)
    zeros = lambda *shape: jnp.zeros(shape, jnp.float32)
    return Memory(visual=zeros(rows, c + p * c), slot=jnp.zeros(rows, jnp.int32),
                  instructions=zeros(1, shapes.instruction_dim),
                  actions=zeros(rows, shapes.action_tokens * shapes.action_dim), reward=zeros(rows),
                  valid=jnp.ones(rows, bool), site=jnp.zeros(rows, jnp.int32))


class KeyMLP(nn.Module):
    """f_key = f_query: [f_vis, f_prop] and e(l) -> GELU hidden layer -> ``key_dim``. With ``slot`` the
    instructions are per rollout slot and each row reads its slot's."""

    hidden: int
    key_dim: int

    @nn.compact
    def __call__(self, visual, instruction, slot=None):
        lang = nn.Dense(self.hidden, use_bias=False, name="instruction")(instruction)
        if slot is not None:
            lang = lang[slot]
        h = nn.gelu(nn.Dense(self.hidden, name="visual")(visual) + lang)
        return nn.Dense(self.key_dim, name="out")(h)


def _unit(x, eps: float = 1e-6):
    return x / (jnp.linalg.norm(x, axis=-1, keepdims=True) + eps)


def neighbours(query, keys, memory: Memory, k: int, site=None):
    """(rows [..., K] int32, found [..., K] bool): the K stored rows of highest cosine between ``query [..., d]``
    and ``keys [N, d]``, among the rows of the query's ``site`` (None: every row)."""
    ok = memory.valid
    if site is not None:
        ok = ok & (memory.site == jnp.asarray(site, jnp.int32)[..., None])
    cos = jnp.where(ok, _unit(query) @ _unit(keys).T, -jnp.inf)
    top, rows = jax.lax.top_k(cos, min(int(k), keys.shape[0]))
    return rows.astype(jnp.int32), jnp.isfinite(top)


def neighbour_features(memory: Memory, rows) -> jax.Array:
    """s~ [..., K, F] = [f_vis, f_prop, e(l), a, r] of the bank rows ``rows [..., K]``."""
    return jnp.concatenate([memory.visual[rows], memory.instructions[memory.slot[rows]], memory.actions[rows],
                            memory.reward[rows][..., None]], axis=-1)


class RetrievalContext(nn.Module):
    """u_t [..., width] from the state [f_vis, f_prop] [..., V] and e(l) [..., D_l] of the current step, over the bank
    rows in ``memory`` (zero where no row is found, e.g. an empty bank or none of the query's ``site``)."""

    neighbours: int
    key_dim: int
    hidden: int
    width: int

    @nn.compact
    def __call__(self, visual, instruction, memory: Memory, site=None):
        f = KeyMLP(self.hidden, self.key_dim, name="key_mlp")
        query = f(visual, instruction)
        keys = jax.lax.stop_gradient(f(memory.visual, memory.instructions, memory.slot))  # no gradient through top-K
        rows, found = neighbours(query, keys, memory, self.neighbours, site)
        feats = neighbour_features(memory, rows)
        logits = jnp.einsum("...d,...kd->...k", query, nn.Dense(self.key_dim, use_bias=False, name="w_a")(feats))
        logits = jnp.where(found, logits / math.sqrt(self.key_dim), -1e30)
        alpha = jax.nn.softmax(logits, axis=-1) * found
        values = nn.Dense(self.width, use_bias=False, name="w_v")(feats)
        return jnp.einsum("...k,...kw->...w", alpha, values)


# ----------------------------------------------------------------------------------------------- the learner
def bank_rows(config, bank) -> Memory:
    """The rows of ``bank`` as the networks of ``config`` read them (``Learner.bank_memory``)."""
    return memory(bank, config.method.proprio_tokens)


def zero_rows(config) -> Memory:
    """``r2a.neighbours`` zero rows, to initialise the networks (``Learner.dummy_memory``)."""
    return dummy_memory(config.shapes, config.method.proprio_tokens, config.r2a.neighbours)


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None) -> Context:
    """The state with the bank rows u_t attends over (``memory``, a ``Memory``: built from ``bank`` when None),
    restricted to ``site`` (``rows`` unused)."""
    memory = bank_rows(config, bank) if memory is None else memory
    return Context(tokens, base_action(latent_action, config), None, None, None,
                   state_instruction(config, tokens, instruction), memory, site)


def frozen(policy, config, params, bank):
    """The residual frozen, its retrieval on: u_t over ``bank`` (the rows' features built once per rollout; each
    env keeps to its site), a0 + scale*tanh(mu(s_t, u_t))."""
    rows = bank_rows(config, bank)

    def control(env_state, base_latent, memory, rng):
        ctx = context(config, bank, env_state.obs, jnp.asarray(base_latent, jnp.float32), None,
                      instruction=controllers.instructions(policy, env_state), memory=rows,
                      site=controllers.env_site(env_state))
        executed = ctx.base_action + residual_of(params, ctx, config)
        return executed, memory, controllers.eval_info(executed)

    return control


LEARNER = Learner(R2A, context=context, frozen=frozen, bank_memory=bank_rows, dummy_memory=zero_rows)
