"""The GC-TTT-style test-time training baseline (paper App. B.4, "GC-TTT-style test-time training baseline"): an
adapted, critic-free GC-TTT (Sun et al., 2020) on the frozen base policy, as the paper builds it.

Pre-training: a goal-conditioned residual policy pi_phi(Delta a | s, g), trained by the same residual SAC loop as
every learner on the env reward (this learner: the networks read the frame F_t, f_prop and the goal
g's instruction embedding e(g)). The offline replay D: the transitions (s_t, a_t, r_t, s_{t+1}, g) of a bank's
rollouts (the offline bank and rollouts of the pre-trained stochastic policy, ``replay_bank``),
each with its state embedding z_t (the mean-max key, EFN's state embedding), e(g) and the discounted return
R_traj = sum_t gamma^t r_t of its episode (``replay``).

Before each evaluation episode, from its first frame o_0 and goal g* (``adapt``):

    sim_i = cos(z_0, z_i) + lam cos(e(g*), e(g_i))                 over D's transitions
    D_rel = the top-M transitions by sim_i;  D_good = the ``keep_percent`` % of D_rel with the highest R_traj
    N Adam steps on L(phi) = -E_{D_good}[log pi_phi(a_i - a0_i | s_i, g*)]

then the episode runs with the adapted policy, and the weights return to phi_0 for the next episode. Only the
actor's output head adapts (``networks.HEAD_LAYERS``, "only adapts the lightweight residual head"), so the features
below it are computed once per transition; the residual target of a_i is its executed latent action minus the base
action a0_i at s_i. Every env of an evaluation wave adapts its own copy of the head (``adapt_wave``, a vmap), inside
the compiled rollout; EFN's weights never change, GC-TTT's change per episode.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from efn_jax.config import EFNConfig
from efn_jax.config.learners import GCTTT
from efn_jax.learners.base import Learner, state_instruction
from efn_jax.learning import controllers
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import residual_of
from efn_jax.learning.controllers import Branch
from efn_jax.learning.networks import HEAD_LAYERS, Context, actor_head, base_action, policy_features
from efn_jax.memory import growth
from efn_jax.memory.collect import append_episodes, run_episodes
from efn_jax.memory.keys import mean_max_key

class Replay(NamedTuple):
    """D over the rows of a bank (``replay``): every stored step is one transition."""

    tokens: jax.Array  # [N, L, C] s_t's frame F_t
    base: jax.Array  # [N, T_a, D_a] a0_t at s_t
    executed: jax.Array  # [N, T_a, D_a] a_t, the latent action executed
    keys: jax.Array  # [N, C] z_t = f_enc(s_t), the mean-max key
    next_row: jax.Array  # [N] int32 the row of s_{t+1} (-1 after the last stored step)
    reward: jax.Array  # [N] r_t, the env's sparse reward (1 at the last step of a successful rollout)
    returns: jax.Array  # [N] R_traj of the row's episode
    slot: jax.Array  # [N] int32 the row's rollout (its goal is ``goals[slot]``)
    goals: jax.Array  # [R, D_l] e(g) of each rollout
    valid: jax.Array  # [N] bool a stored step


def replay(bank, gamma: float) -> Replay:
    """D of ``bank`` (an ``ExperienceBank``): its stored steps as transitions, R_traj = gamma^(L-1) for a
    successful episode of L steps (the sparse reward comes at its last step), 0 otherwise. Jittable."""
    rows = jnp.arange(bank.capacity)
    slot = bank.row_slot(rows).astype(jnp.int32)
    success, length = bank.rollout_success[slot], bank.rollout_length[slot]
    last = bank.valid & (bank.successor < 0)
    returns = jnp.where(success, jnp.power(jnp.float32(gamma), jnp.maximum(length - 1, 0).astype(jnp.float32)), 0.0)
    return Replay(tokens=bank.tokens, base=bank.actions, executed=bank.executed, keys=bank.keys,
                  next_row=bank.successor, reward=(last & success).astype(jnp.float32),
                  returns=jnp.where(bank.valid, returns, 0.0), slot=slot, goals=bank.rollout_instruction,
                  valid=bank.valid)


def _unit(x, eps: float = 1e-6):
    x = jnp.asarray(x, jnp.float32)
    return x / (jnp.linalg.norm(x, axis=-1, keepdims=True) + eps)


def relevance(d: Replay, z0, goal, lam: float):
    """sim_i = cos(z_0, z_i) + lam cos(e(g*), e(g_i)) [N] (-inf for rows that hold no transition)."""
    sim = _unit(d.keys) @ _unit(z0) + lam * (_unit(d.goals) @ _unit(goal))[d.slot]
    return jnp.where(d.valid, sim, -jnp.inf)


def select(d: Replay, z0, goal, config: EFNConfig):
    """(rows [K] int32, ok [K] bool): D_good, the ``keep`` transitions of highest R_traj among the ``top_m`` most
    relevant (ties in return go to the more relevant); ``ok`` False where D held fewer transitions."""
    g = config.gcttt
    m = min(g.top_m, d.keys.shape[0])
    rel, rel_rows = jax.lax.top_k(relevance(d, z0, goal, g.lam), m)  # best first
    found = jnp.isfinite(rel)
    _, pick = jax.lax.top_k(jnp.where(found, d.returns[rel_rows], -jnp.inf), min(config.gcttt.keep, m))
    return rel_rows[pick].astype(jnp.int32), found[pick]


def head(actor_params) -> dict:
    """The actor's output head, {name: {kernel, bias}} of ``HEAD_LAYERS``: the parameters GC-TTT adapts."""
    return {name: actor_params["params"][name] for name in HEAD_LAYERS}


def bc_loss(head_params, config: EFNConfig, features, residual, ok):
    """-mean over the ``ok`` transitions of log pi(residual | features) under the head ``head_params``."""
    mean, log_std = actor_head(config, head_params, features)
    nll = -residual_lib.log_prob(mean, log_std, residual, residual_lib.scale(config))
    return jnp.sum(jnp.where(ok, nll, 0.0)) / jnp.maximum(jnp.sum(ok), 1)


def adapt(config: EFNConfig, actor_params, d: Replay, tokens0, goal):
    """The head adapted for one episode from its first frame ``tokens0 [L, C]`` and goal ``goal [D_l]``:
    ``gcttt.steps`` Adam steps of the behaviour-cloning loss on D_good, from the pre-trained head."""
    rows, ok = select(d, mean_max_key(tokens0), goal, config)
    base = d.base[rows].astype(jnp.float32)
    ctx = Context(d.tokens[rows].astype(jnp.float32), base, None, None, None,
                  jnp.broadcast_to(goal, (rows.shape[0],) + goal.shape))
    features = jax.lax.stop_gradient(policy_features(config, actor_params, ctx))
    residual = d.executed[rows].astype(jnp.float32) - base
    opt = optax.adam(config.gcttt.lr)

    def step(carry, _):
        params, opt_state = carry
        grads = jax.grad(bc_loss)(params, config, features, residual, ok)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    start = head(actor_params)
    (adapted, _), _ = jax.lax.scan(step, (start, opt.init(start)), None, length=config.gcttt.steps)
    return adapted


def adapt_wave(config: EFNConfig, actor_params, d: Replay, tokens0, goals):
    """``adapt`` for every env of a wave: first frames ``tokens0 [E, L, C]``, goals ``goals [E, D_l]`` -> heads with
    a leading axis E."""
    return jax.vmap(adapt, in_axes=(None, None, None, 0, 0))(config, actor_params, d, tokens0, goals)


def residual(config: EFNConfig, actor_params, heads, ctx: Context):
    """The deterministic residual scale * tanh(mu) [E, T_a, D_a] of every env under its own adapted head (``heads``
    with a leading axis E) on its context ``ctx`` (leading axis E)."""
    features = policy_features(config, actor_params, ctx)
    mean, _ = jax.vmap(lambda h, f: actor_head(config, h, f))(heads, features)
    return residual_lib.deterministic(mean, residual_lib.scale(config))


# ----------------------------------------------------------------------------------------------- the learner
REPLAY_STREAM = 30_000  # the key stream of the pre-trained policy's replay rollouts (beside training's own)


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None) -> Context:
    """The state alone: F_t, a0_t and e(l) (``bank``, ``rows`` and the previous step unused)."""
    return Context(tokens, base_action(latent_action, config), None, None, None,
                   state_instruction(config, tokens, instruction))


def pretrained(policy, config, params, deterministic: bool = True):
    """The pre-trained residual, not adapted: a0 + scale*tanh(mu(s_t, g)), or (not ``deterministic``) a residual
    sampled from pi(. | s_t, g), as during its training."""

    def control(env_state, base_latent, memory, rng):
        ctx = context(config, None, env_state.obs, jnp.asarray(base_latent, jnp.float32), None,
                      instruction=controllers.instructions(policy, env_state))
        executed = ctx.base_action + residual_of(params, ctx, config, deterministic, rng)
        return executed, memory, controllers.eval_info(executed)

    return control


def adapted(policy, config, params):
    """The residual with each env's head as ``prepare`` adapted it for the episode: the controller's memory holds
    the heads ({name: {kernel, bias}} of ``HEAD_LAYERS``, each with a leading axis E: ``pretrained_heads``)."""

    def control(env_state, base_latent, heads, rng):
        ctx = context(config, None, env_state.obs, jnp.asarray(base_latent, jnp.float32), None,
                      instruction=controllers.instructions(policy, env_state))
        executed = ctx.base_action + residual(config, params, heads, ctx)
        return executed, heads, controllers.eval_info(executed)

    return control


def pretrained_heads(params, num_envs: int) -> dict:
    """Every env's head before ``prepare`` adapts it: the pre-trained one, with a leading axis E."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), head(params))


def prepare(policy, config, params, replay: Replay):
    """The test-time training before the episodes: every env's head adapted from the pre-trained one on the
    transitions of ``replay`` (D) that its first frame and goal select (``gcttt.adapt_wave``); the pre-trained
    weights never change, so the next episode starts from them again."""

    def run(env_state, heads, rng):
        return adapt_wave(config, params, replay, env_state.obs, controllers.instructions(policy, env_state))

    return run


def branch(policy, config, args, bank, num_envs: int) -> Branch:
    """The adapted residual and its test-time training on the checkpoint's replay D (``args["bank"]``)."""
    params, d = args["params"], replay(args["bank"], config.sac.gamma)
    return Branch(adapted(policy, config, params), prepare(policy, config, params, d),
                  pretrained_heads(params, num_envs))


def replay_bank(config, spec, offline, params):
    """The offline replay D "collected during pre-training" (App. B.4), as a bank: the offline bank's rollouts and
    ``gcttt.replay_rollouts_per_task`` rollouts per task and site (on average) of the pre-trained policy sampling its
    residual as SAC's behaviour policy does, every finished one kept (their executed latent actions are the
    behaviour-cloning targets)."""
    g = config.gcttt
    n = g.replay_rollouts_per_task * len(spec.task_ids) * spec.num_sites
    if n == 0:
        return offline
    env, policy = spec.make_env(n), spec.policy
    run = jax.jit(lambda p, rng: run_episodes(env, policy, pretrained(policy, config, p, deterministic=False),
                                              (), n, spec.horizon, rng))
    episodes = run(params, jax.random.key(config.train.seed + REPLAY_STREAM))
    bank = growth.starting_bank(offline, max_vol=g.replay_rollouts_per_task, num_suite_tasks=len(spec.task_ids),
                                slot_len=spec.horizon, num_sites=spec.num_sites, seed=config.train.seed)
    return jax.jit(append_episodes, static_argnums=2)(bank, episodes, policy, episodes.finished)


LEARNER = Learner(GCTTT, context=context,
                  frozen=lambda policy, config, params, bank: pretrained(policy, config, params), branch=branch,
                  export_args=lambda baseline: dict(params=baseline.params, bank=baseline.bank),
                  export_bank=replay_bank)
