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
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.networks import Context, TwinCritic, init_params, policy_distribution
from efn_jax.learning.reward import RunningNorm, initial_norm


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
    valid: jax.Array | None = None  # 1 where the residual acted on a retrieved row at t (1 without retrieval)
    next_valid: jax.Array | None = None  # the same at t+1: where it is 0 the deployed policy executes a0 there
    teacher: jax.Array | None = None  # the teacher's correction at t, latent units [T_a, D_a] (sac.teacher_weight)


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
    """H_target of the unit residual y = tanh(u) (``efn_jax.learning.residual``, where log pi lives):
    -kappa * dim(Delta a) (App. B.2), or with ``sac.target_std`` the entropy of a Gaussian of that pre-tanh std,
    dim * (log(target_std) + log(2 pi e) / 2), so that the exploration settles at that fraction of the range. Neither
    depends on the residual's scale."""
    dim = config.shapes.action_tokens * config.shapes.action_dim
    if config.sac.target_std is None:
        return -config.sac.entropy_kappa * dim
    return dim * (math.log(config.sac.target_std) + 0.5 * math.log(2 * math.pi * math.e))


def init_training_state(config: EFNConfig, rng, memory=None) -> TrainingState:
    """The state before the first update; ``memory``: the zero bank rows of a learner whose networks read the bank's
    rows (``networks.dummy_context``)."""
    params_rng, rng = jax.random.split(rng)
    params = init_params(config, params_rng, memory)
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
    return squash(config, policy_distribution(config, actor_params, ctx, drop_rng, train), rng, ctx)


def squash(config: EFNConfig, distribution, rng, ctx: Context | None = None):
    """``sample_action`` from the actor's output ``(mean, log_std)`` at ``ctx`` (its copy path's inputs, where the
    config has one); ``rng`` is the key ``sample_action`` takes."""
    _, noise_rng = jax.random.split(rng)
    return residual_lib.squash(config, distribution, noise_rng, ctx)


def q_values(config: EFNConfig, critic_params, ctx: Context, residual):
    """Q_theta_i(c_t, a0_t + Delta a_t) for both critics: [2, ...]."""
    return TwinCritic(config).apply(critic_params, ctx.tokens, ctx.ret_tokens, ctx.base_action + residual,
                                    ctx.ret_action, ctx.ret_next_tokens, ctx.instruction, ctx.memory, ctx.site,
                                    ctx.ret_correction)


def masked_mean(x, weight=None):
    """The mean of ``x`` over the entries where ``weight`` is 1 (all of them for None)."""
    if weight is None:
        return jnp.mean(x)
    return jnp.sum(weight * x) / jnp.maximum(jnp.sum(weight), 1.0)


# ----------------------------------------------------------------------------- losses (Sec. 3.3)
def critic_target(config: EFNConfig, state: TrainingState, next_ctx: Context, reward, discount, rng,
                  next_distribution=None, next_valid=None):
    """y_t = r_t + gamma * discount * (min_i Q_target_i(c_{t+1}, a0_{t+1} + Delta a') - alpha log pi(Delta a')),
    the entropy term only with ``sac.backup_entropy``. Where ``next_valid`` is 0 (no retrieved row at t+1) the next
    action is a0_{t+1} with no entropy, what the deployed policy does there.

    ``next_distribution``: the actor's ``(mean, log_std)`` at ``next_ctx`` when the caller already has it."""
    if next_distribution is None:
        next_distribution = policy_distribution(config, state.actor_params, next_ctx)
    next_residual, next_log_prob = squash(config, next_distribution, rng, next_ctx)
    if next_valid is not None:
        acts = next_valid.astype(bool)
        next_residual = jnp.where(acts[..., None, None], next_residual, 0.0)
        next_log_prob = jnp.where(acts, next_log_prob, 0.0)
    next_q = jnp.min(q_values(config, state.target_critic_params, next_ctx, next_residual), axis=0)
    entropic = config.sac.backup_entropy and not config.method.deterministic
    soft_value = next_q - jnp.exp(state.log_alpha) * next_log_prob if entropic else next_q
    return jax.lax.stop_gradient(reward + config.sac.gamma * discount * soft_value)


def critic_loss(critic_params, config: EFNConfig, ctx: Context, residual, target, mask):
    """L_critic = sum_i E[(Q_i(c_t, a0_t + Delta a_t) - y_t)^2], truncated transitions masked out."""
    q = q_values(config, critic_params, ctx, residual)
    per_sample = jnp.sum(jnp.square(q - target[None]), axis=0)
    return masked_mean(per_sample, mask), jnp.mean(q)


def teacher_error(config: EFNConfig, distribution, ctx: Context, teacher):
    """Per entry: the deterministic residual (the squashed mean, with the copy path where it is on) less the
    teacher's correction clipped to the range, in units of the residual's range."""
    scale = residual_lib.scale(config)
    own = residual_lib.deterministic(distribution[0], scale, residual_lib.copy_of(config, ctx))
    target = jnp.clip(teacher.astype(jnp.float32), -scale, scale)
    return (own - target) / scale


def teacher_loss(error):
    """Per sample: the mean squared ``teacher_error``."""
    return jnp.mean(jnp.square(error), axis=(-2, -1))


def actor_loss(actor_params, config: EFNConfig, critic_params, log_alpha, ctx: Context, rng, weight=None,
               teacher=None):
    """L_actor = E[alpha log pi(Delta a | c) - min_i Q_i(c, a0 + Delta a)], Delta a reparameterised, plus
    ``sac.teacher_weight`` times ``teacher_loss``; the means over the samples where ``weight`` is 1."""
    drop_rng, _ = jax.random.split(rng)
    distribution = policy_distribution(config, actor_params, ctx, drop_rng, train=True)
    return actor_loss_of_distribution(distribution, config, critic_params, log_alpha, ctx, rng, weight, teacher)


def actor_loss_of_distribution(distribution, config: EFNConfig, critic_params, log_alpha, ctx: Context, rng,
                               weight=None, teacher=None):
    """``actor_loss`` as a function of the actor's output ``(mean, log_std)`` at ``ctx``; returns
    ``(loss, (log pi, teacher loss))``."""
    residual, log_prob = squash(config, distribution, rng, ctx)
    min_q = jnp.min(q_values(config, critic_params, ctx, residual), axis=0)
    alpha = 0.0 if config.method.deterministic else jnp.exp(log_alpha)
    loss = masked_mean(alpha * log_prob - min_q, weight)
    distill = jnp.zeros(())
    if teacher is not None and config.sac.teacher_weight > 0:
        distill = masked_mean(teacher_loss(teacher_error(config, distribution, ctx, teacher)), weight)
        loss = loss + config.sac.teacher_weight * distill
    return loss, (log_prob, distill)


def alpha_loss(log_alpha, log_prob, entropy_target: float, weight=None):
    """L_alpha = -log alpha * (log pi + H_target) (App. B.2), over the samples where ``weight`` is 1: the
    temperature is learned as log alpha, so it stays positive and moves by relative steps."""
    return -masked_mean(log_alpha * jax.lax.stop_gradient(log_prob + entropy_target), weight)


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


def policy_logs(config: EFNConfig, distribution, weight) -> dict:
    """The actor's output on a batch, over the samples where ``weight`` is 1: how far its squashed mean sits in the
    residual's range (mean |tanh(mean)|, 1 = saturated) and its mean log-std (empty without ``distribution``)."""
    if distribution is None:
        return {}
    mean, log_std = distribution
    per = lambda x: jnp.mean(x, axis=(-2, -1))
    return dict(mean_abs=masked_mean(per(jnp.abs(jnp.tanh(mean))), weight), log_std=masked_mean(per(log_std), weight))


def _group_mean(x, axis_name):
    """Mean over the data-parallel groups named by ``axis_name`` (identity for None)."""
    return x if axis_name is None else jax.lax.pmean(x, axis_name)


def alpha_update(config: EFNConfig, state: TrainingState, alpha_opt, log_prob, valid, mean):
    """(alpha loss, log alpha, its optimizer state) after one temperature step; unchanged for a deterministic
    actor. ``mean`` averages the gradient over the data-parallel groups."""
    if config.method.deterministic:
        return jnp.zeros(()), state.log_alpha, state.alpha_opt_state
    al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, log_prob, target_entropy(config), valid)
    al_update, alpha_opt_state = alpha_opt.update(mean(al_grad), state.alpha_opt_state, state.log_alpha)
    return al_loss, optax.apply_updates(state.log_alpha, al_update), alpha_opt_state


def sgd_step(config: EFNConfig, state: TrainingState, ctx: Context, next_ctx: Context, batch: Transition,
             axis_name=None):
    """Critic update, actor update, temperature update and the soft target update (Algorithm B.1).

    ``axis_name``: the data-parallel axes (``efn_jax.running.parallel``): each group computes its gradients on its own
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
        target = critic_target(config, state, next_ctx, batch.reward, batch.discount, target_rng, next_distribution,
                               batch.next_valid)
    with jax.named_scope("critic_update"):
        (c_loss, mean_q), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, config, ctx, batch.residual, target, batch.mask)
        c_grads = mean(c_grads)
        with jax.named_scope("optimizer"):
            c_updates, critic_opt_state = critic_opt.update(c_grads, state.critic_opt_state, state.critic_params)
            critic_params = optax.apply_updates(state.critic_params, c_updates)

    with jax.named_scope("actor_update"):
        if shared:
            (a_loss, (log_prob, distill)), g = jax.value_and_grad(actor_loss_of_distribution, has_aux=True)(
                distribution, config, critic_params, state.log_alpha, ctx, actor_rng, batch.valid, batch.teacher)
            a_grads = actor_pullback(g)
        else:
            (a_loss, (log_prob, distill)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
                state.actor_params, config, critic_params, state.log_alpha, ctx, actor_rng, batch.valid,
                batch.teacher)
        a_grads = mean(a_grads)
        with jax.named_scope("optimizer"):
            a_updates, actor_opt_state = actor_opt.update(a_grads, state.actor_opt_state, state.actor_params)
            actor_params = optax.apply_updates(state.actor_params, a_updates)

    al_loss, log_alpha, alpha_opt_state = alpha_update(config, state, alpha_opt, log_prob, batch.valid, mean)
    if config.sac.actor_warmup > 0:  # critic-only steps first: the actor and alpha keep their initial values
        actor_params, actor_opt_state, log_alpha, alpha_opt_state = jax.tree.map(
            lambda new, old: jnp.where(state.grad_steps >= config.sac.actor_warmup, new, old),
            (actor_params, actor_opt_state, log_alpha, alpha_opt_state),
            (state.actor_params, state.actor_opt_state, state.log_alpha, state.alpha_opt_state))

    with jax.named_scope("target_update"):
        target_critic_params = polyak(state.target_critic_params, critic_params, config.sac.tau)
    new_state = state.replace(
        actor_params=actor_params, critic_params=critic_params,
        target_critic_params=target_critic_params,
        actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state, alpha_opt_state=alpha_opt_state,
        log_alpha=log_alpha, rng=rng, grad_steps=state.grad_steps + 1)
    metrics = dict(critic_loss=c_loss, actor_loss=a_loss, alpha_loss=al_loss, alpha=jnp.exp(log_alpha),
                   entropy=-masked_mean(log_prob, batch.valid), mean_q=mean_q, target_q=jnp.mean(target),
                   teacher_loss=distill, **policy_logs(config, distribution if shared else None, batch.valid))
    return new_state, jax.tree.map(mean, metrics)
