"""Soft Actor-Critic for the EFN residual (Sec. 3.3, App. B.2): training state, losses, one gradient step.

Everything here is pure and jittable; the vectorized collection loop that feeds it lives in ``training.py``.
The context c_t of the paper (Sec. 3.3: enc(F_t, a0_t, F_hat, a_hat, l)) enters the networks as the 4-tuple
``(F_t, a0_t, F_hat, a_hat)`` (``networks.Context``, built by the learner's ``context``, ``efn_jax.learners``), as
in App. B.3, where the instruction l acts through retrieval's filter only; ``method.experience_context="transition"``
adds the retrieved step's successor F_hat+ and l (Sec. 3.3-3.4). The ResAct-style baseline fills the retrieved slots
with (F_t - F_{t-1}, a_{t-1}) instead; R2A and GC-TTT read the state [F_t, f_prop, l], R2A with its retrieval context
u_t (App. B.4). The same losses and steps train every one of them.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from efn_jax.config import EFNConfig
from efn_jax import residual as residual_lib
from efn_jax.networks import Context, TwinCritic, init_params, policy_distribution
from efn_jax.reward import RunningNorm, initial_norm


class Transition(NamedTuple):
    """One replay entry. The retrieved experience is stored as its bank row (``row``/``next_row``), never copied."""

    tokens: jax.Array  # F_t
    next_tokens: jax.Array  # F_{t+1}
    base_action: jax.Array  # a0_t
    next_base_action: jax.Array  # a0_{t+1}
    residual: jax.Array  # Delta a_t
    prev_tokens: jax.Array  # F_{t-1} (ResAct inputs; [..., L, 0] in EFN's replay, which does not need it)
    prev_action: jax.Array  # a_{t-1} executed (ResAct inputs)
    row: jax.Array  # bank row retrieved at t (float in the replay, exact below 2^24)
    next_row: jax.Array  # bank row retrieved at t+1
    reward: jax.Array  # the training reward (dense Eq. 13, normalised; or the env's sparse reward)
    discount: jax.Array  # 0 at a true terminal, else 1
    mask: jax.Array  # 0 for transitions cut by an episode end that is not a terminal (truncation)
    success: jax.Array  # the env's sparse success flag, kept even when it is not the reward
    task_id: jax.Array  # the episode's task (float, exact below 2^24): l for the "transition" context
    site: jax.Array | None = None  # the episode's deployment site (float; R2A only, whose u_t keeps to it)


@struct.dataclass
class TrainingState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    log_alpha: jax.Array
    reward_norm: RunningNorm
    rng: jax.Array
    env_steps: jax.Array  # int32 env decision steps summed over envs
    grad_steps: jax.Array  # int32


def optimizers(config: EFNConfig):
    """Adam for the actor, the critics and log alpha (App. B.2); ``sac.flat_optimizer`` runs the first two over
    one concatenated vector each."""
    s = config.sac
    network_adam = (lambda lr: optax.flatten(optax.adam(lr))) if s.flat_optimizer else optax.adam
    return network_adam(s.actor_lr), network_adam(s.critic_lr), optax.adam(s.alpha_lr)


def target_entropy(config: EFNConfig) -> float:
    """H_target = -kappa * dim(Delta a) (App. B.2); with ``sac.target_std`` the entropy of a Gaussian of that
    pre-tanh std times the residual's range per dimension, dim * (log(target_std * scale) + log(2 pi e) / 2),
    so that the exploration settles at a fixed fraction of the range."""
    dim = config.shapes.action_tokens * config.shapes.action_dim
    if config.sac.target_std is None:
        return -config.sac.entropy_kappa * dim
    return dim * (math.log(config.sac.target_std * residual_lib.scale(config)) + 0.5 * math.log(2 * math.pi * math.e))


def init_training_state(config: EFNConfig, rng) -> TrainingState:
    params_rng, rng = jax.random.split(rng)
    params = init_params(config, params_rng)
    actor_opt, critic_opt, alpha_opt = optimizers(config)
    log_alpha = jnp.asarray(jnp.log(config.sac.init_alpha), jnp.float32)
    return TrainingState(
        actor_params=params["actor"], critic_params=params["critic"], target_critic_params=params["critic"],
        actor_opt_state=actor_opt.init(params["actor"]), critic_opt_state=critic_opt.init(params["critic"]),
        alpha_opt_state=alpha_opt.init(log_alpha), log_alpha=log_alpha,
        reward_norm=initial_norm(),
        rng=rng, env_steps=jnp.zeros((), jnp.int32), grad_steps=jnp.zeros((), jnp.int32))


# ----------------------------------------------------------------------------- episode ends
def episode_ends(config: EFNConfig, reward, keep, success):
    """(reward, discount, mask) of one actor step's transitions. ``keep``: the step did not end an episode (and,
    with retrieval, had a valid retrieved row); ``success``: it ended one successfully.

    Env reward: a success is a true terminal (discount 0, kept). Dense reward: every episode end is cut out of the
    loss (mask 0; its next frame already belongs to the reset episode), unless ``method.success_bonus`` > 0, which
    makes a success a kept terminal whose reward is the bonus."""
    success = success.astype(bool)
    if config.method.reward_source == "env" or config.method.success_bonus > 0:
        if config.method.reward_source == "dense":
            reward = jnp.where(success, config.method.success_bonus, reward)
        return reward, 1.0 - success.astype(jnp.float32), (keep | success).astype(jnp.float32)
    return reward, jnp.ones_like(reward), keep.astype(jnp.float32)


# ----------------------------------------------------------------------------- policy
def sample_action(config: EFNConfig, actor_params, ctx: Context, rng, train: bool = False):
    """(Delta a, log pi). The w/o-SAC ablation uses the squashed mean with log pi = 0."""
    drop_rng, _ = jax.random.split(rng)
    return squash(config, policy_distribution(config, actor_params, ctx, drop_rng, train), rng)


def squash(config: EFNConfig, distribution, rng):
    """``sample_action`` from the actor's output ``(mean, log_std)``; ``rng`` is the key ``sample_action`` takes."""
    _, noise_rng = jax.random.split(rng)
    return residual_lib.squash(config, distribution, noise_rng)


def q_values(config: EFNConfig, critic_params, ctx: Context, residual):
    """Q_theta_i(c_t, a0_t + Delta a_t) for both critics: [2, ...]."""
    return TwinCritic(config).apply(critic_params, ctx.tokens, ctx.ret_tokens, ctx.base_action + residual,
                                    ctx.ret_action, ctx.ret_next_tokens, ctx.instruction, ctx.memory, ctx.site,
                                    ctx.ret_correction)


# ----------------------------------------------------------------------------- losses (Sec. 3.3)
def critic_target(config: EFNConfig, state: TrainingState, next_ctx: Context, reward, discount, rng,
                  next_distribution=None):
    """y_t = r_t + gamma * discount * (min_i Q_target_i(c_{t+1}, a0_{t+1} + Delta a') - alpha log pi(Delta a')).

    ``next_distribution``: the actor's ``(mean, log_std)`` at ``next_ctx`` when the caller already has it."""
    if next_distribution is None:
        next_distribution = policy_distribution(config, state.actor_params, next_ctx)
    next_residual, next_log_prob = squash(config, next_distribution, rng)
    next_q = jnp.min(q_values(config, state.target_critic_params, next_ctx, next_residual), axis=0)
    alpha = 0.0 if config.method.deterministic else jnp.exp(state.log_alpha)
    soft_value = next_q - alpha * next_log_prob
    return jax.lax.stop_gradient(reward + config.sac.gamma * discount * soft_value)


def critic_loss(critic_params, config: EFNConfig, ctx: Context, residual, target, mask):
    """L_critic = sum_i E[(Q_i(c_t, a0_t + Delta a_t) - y_t)^2], truncated transitions masked out."""
    q = q_values(config, critic_params, ctx, residual)
    per_sample = jnp.sum(jnp.square(q - target[None]), axis=0)
    loss = jnp.sum(mask * per_sample) / jnp.maximum(jnp.sum(mask), 1.0)
    return loss, jnp.mean(q)


def actor_loss(actor_params, config: EFNConfig, critic_params, log_alpha, ctx: Context, rng):
    """L_actor = E[alpha log pi(Delta a | c) - min_i Q_i(c, a0 + Delta a)], Delta a reparameterised."""
    drop_rng, _ = jax.random.split(rng)
    distribution = policy_distribution(config, actor_params, ctx, drop_rng, train=True)
    return actor_loss_of_distribution(distribution, config, critic_params, log_alpha, ctx, rng)


def actor_loss_of_distribution(distribution, config: EFNConfig, critic_params, log_alpha, ctx: Context, rng):
    """``actor_loss`` as a function of the actor's output ``(mean, log_std)`` at ``ctx``."""
    residual, log_prob = squash(config, distribution, rng)
    min_q = jnp.min(q_values(config, critic_params, ctx, residual), axis=0)
    alpha = 0.0 if config.method.deterministic else jnp.exp(log_alpha)
    return jnp.mean(alpha * log_prob - min_q), log_prob


def alpha_loss(log_alpha, log_prob, entropy_target: float):
    """L_alpha = -log alpha * (log pi + H_target) (App. B.2)."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + entropy_target))


def polyak(target, online, tau: float):
    """theta_bar <- (1 - tau) theta_bar + tau theta."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


# ----------------------------------------------------------------------------- one gradient step
def shared_policy_forward(config: EFNConfig, actor_params, ctx: Context, next_ctx: Context):
    """One actor forward over ``ctx`` and ``next_ctx`` stacked on the batch axis, for a gradient step whose actor
    loss (at ``ctx``) and critic target (at ``next_ctx``) both read the actor before its update. One forward's kernels
    instead of two (a gradient step is bound by its kernel count); the backward then runs over both halves, the
    second with a zero cotangent. Only without dropout, where the loss's train-mode forward equals the target's.

    Returns ``(distribution at ctx, distribution at next_ctx (no gradient), pullback)``: ``pullback(g)`` maps the
    loss's cotangent ``g`` on the first distribution to the gradient with respect to ``actor_params``."""
    n = ctx.tokens.shape[0]
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), ctx._replace(memory=None),
                        next_ctx._replace(memory=None))._replace(memory=ctx.memory)  # one bank for both halves

    def forward(params):
        mean, log_std = policy_distribution(config, params, both)
        return (mean[:n], log_std[:n]), (mean[n:], log_std[n:])

    (distribution, next_distribution), vjp = jax.vjp(forward, actor_params)
    no_cotangent = jax.tree.map(jnp.zeros_like, next_distribution)
    pullback = lambda g: vjp((g, no_cotangent))[0]
    return distribution, jax.lax.stop_gradient(next_distribution), pullback


def _group_mean(x, axis_name):
    """Mean over the data-parallel groups named by ``axis_name`` (identity for None)."""
    return x if axis_name is None else jax.lax.pmean(x, axis_name)


def sgd_step(config: EFNConfig, state: TrainingState, ctx: Context, next_ctx: Context, batch: Transition,
             axis_name=None):
    """Critic update, actor update, temperature update and the soft target update (Algorithm B.1).

    ``axis_name``: the data-parallel axes (``efn_jax.parallel``): each group computes its gradients on its own
    batch, they are averaged over the groups before each optimizer update, and so are the metrics."""
    actor_opt, critic_opt, alpha_opt = optimizers(config)
    mean = lambda x: _group_mean(x, axis_name)
    rng, target_rng, actor_rng = jax.random.split(state.rng, 3)
    shared = config.network.dropout == 0
    next_distribution = None
    if shared:
        with jax.named_scope("policy_forward"):
            distribution, next_distribution, actor_pullback = shared_policy_forward(
                config, state.actor_params, ctx, next_ctx)
    with jax.named_scope("critic_target"):
        target = critic_target(config, state, next_ctx, batch.reward, batch.discount, target_rng, next_distribution)
    with jax.named_scope("critic_update"):
        (c_loss, mean_q), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, config, ctx, batch.residual, target, batch.mask)
        c_grads = mean(c_grads)
        with jax.named_scope("optimizer"):
            c_updates, critic_opt_state = critic_opt.update(c_grads, state.critic_opt_state, state.critic_params)
            critic_params = optax.apply_updates(state.critic_params, c_updates)

    with jax.named_scope("actor_update"):
        if shared:
            (a_loss, log_prob), g = jax.value_and_grad(actor_loss_of_distribution, has_aux=True)(
                distribution, config, critic_params, state.log_alpha, ctx, actor_rng)
            a_grads = actor_pullback(g)
        else:
            (a_loss, log_prob), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
                state.actor_params, config, critic_params, state.log_alpha, ctx, actor_rng)
        a_grads = mean(a_grads)
        with jax.named_scope("optimizer"):
            a_updates, actor_opt_state = actor_opt.update(a_grads, state.actor_opt_state, state.actor_params)
            actor_params = optax.apply_updates(state.actor_params, a_updates)

    if config.method.deterministic:
        al_loss, log_alpha, alpha_opt_state = jnp.zeros(()), state.log_alpha, state.alpha_opt_state
    else:
        al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, log_prob, target_entropy(config))
        al_grad = mean(al_grad)
        al_update, alpha_opt_state = alpha_opt.update(al_grad, state.alpha_opt_state, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, al_update)
    if config.sac.actor_warmup > 0:  # critic-only steps first: the actor and alpha keep their initial values
        actor_moves = state.grad_steps >= config.sac.actor_warmup
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(actor_moves, a, b), new, old)
        actor_params, actor_opt_state = keep((actor_params, actor_opt_state), (state.actor_params, state.actor_opt_state))
        log_alpha, alpha_opt_state = keep((log_alpha, alpha_opt_state), (state.log_alpha, state.alpha_opt_state))

    with jax.named_scope("target_update"):
        target_critic_params = polyak(state.target_critic_params, critic_params, config.sac.tau)
    new_state = state.replace(
        actor_params=actor_params, critic_params=critic_params,
        target_critic_params=target_critic_params,
        actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state, alpha_opt_state=alpha_opt_state,
        log_alpha=log_alpha, rng=rng, grad_steps=state.grad_steps + 1)
    metrics = dict(critic_loss=c_loss, actor_loss=a_loss, alpha_loss=al_loss, alpha=jnp.exp(log_alpha),
                   entropy=-jnp.mean(log_prob), mean_q=mean_q, target_q=jnp.mean(target))
    return new_state, jax.tree.map(mean, metrics)
