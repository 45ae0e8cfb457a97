"""``act``: one EFN decision (Sec. 3.2-3.3, App. B.3) as a pure, jittable function of arrays, and the context
c_t that every actor and critic call reads.

    q_t = mean_max_key(F_t)                                  (Eq. 1-2)
    (row, prob) = retrieve(bank, q_t, l, rng)                 (Sec. 3.2, 3.4: instruction filter, efficiency
                                                                prior, top-k, softmax(s~/tau) or argmax)
    (mu, log sigma) = Actor(F_t, a0_t, F_hat, a_hat)          (App. B.3; with F_hat+ and l for
                                                                method.experience_context="transition")
    Delta a = scale tanh(mu)  (deterministic)  or  scale tanh(u), u ~ N(mu, sigma^2)   (Sec. 3.3)
              (with method.copy_path: w c_hat + (1 - w) of that, efn_jax.learning.residual.Copy)
    a_t = a0_t + Delta a

No Python side effects and no host callbacks: call it inside your own ``jax.jit`` / ``vmap`` / ``lax.scan``
control loop and apply your frozen ``decode`` to the result. ``tokens [..., L, C]``, ``latent_action
[..., T_a, D_a]`` and ``instruction [..., D_l]`` share any leading batch dims (none for one env); one
unbatched instruction is broadcast to the batch. With an empty
bank or no retrieval candidate the residual is zero (the base action is returned) and ``info.fallback`` is
True. ``config.method.direct_action`` (ablation) replaces a0 by zeros, so the actor's output is the whole action.
A baseline's policy (a ``config.method.learner`` whose networks read no retrieved row) is refused with a ValueError:
its actor reads other inputs (``efn_jax.learners`` runs them).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from efn_jax.config import EFNConfig
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.networks import Context, base_action, policy_distribution, uses_correction, uses_transition
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.retrieval import retrieve


class ActInfo(NamedTuple):
    """What ``act`` decided, per query (leading dims of the inputs)."""

    row: jax.Array  # [...] int32 retrieved bank row (0 when not valid)
    successor: jax.Array  # [...] int32 its successor row (0 when not valid)
    prob: jax.Array  # [...] float32 retrieval probability of the chosen row (0 when not valid)
    valid: jax.Array  # [...] bool: a candidate was retrieved
    fallback: jax.Array  # [...] bool: no candidate, so the residual is zero and a_t = a0_t
    residual: jax.Array  # [..., T_a, D_a] float32 Delta a actually applied
    residual_norm: jax.Array  # [...] float32 ||Delta a||_2 over (T_a, D_a)


def actor_variables(params):
    """The actor's Flax variables from either ``init_params``' ``{'actor', 'critic'}`` dict or the actor's own."""
    return params["actor"] if "actor" in params else params


def _take(array, rows):
    return array[rows]


def row_tokens(bank, rows, take=None):
    """F_hat [..., L, C] float32: the tokens of the bank rows ``rows``. ``take(array, rows)`` reads a row-sharded
    bank (``efn_jax.learning.sharding.take_rows``); default ``array[rows]``."""
    return (take or _take)(bank.tokens, jnp.asarray(rows, jnp.int32)).astype(jnp.float32)


def row_actions(bank, rows, retrieved_action: str = "base", take=None):
    """a_hat [..., T_a, D_a] float32 of the bank rows ``rows``: their stored base action a0 (``"base"``) or the
    latent action executed there (``"executed"``, ``config.method.retrieved_action``)."""
    source = bank.executed if retrieved_action == "executed" else bank.actions
    return (take or _take)(source, jnp.asarray(rows, jnp.int32)).astype(jnp.float32)


def bank_rows(bank, rows, take=None, retrieved_action: str = "base"):
    """(F_hat [..., L, C], a_hat [..., T_a, D_a]), float32, of the bank rows ``rows`` (``take`` as in
    ``row_tokens``, ``retrieved_action`` as in ``row_actions``)."""
    return row_tokens(bank, rows, take), row_actions(bank, rows, retrieved_action, take)


def successor_rows(bank, rows, take=None):
    """The row of the step after each of ``rows`` (0 where there is none: ``act``'s convention for no row)."""
    return jnp.maximum((take or _take)(bank.successor, jnp.asarray(rows, jnp.int32)), 0)


def broadcast_instruction(instruction, tokens):
    """The instruction l [..., D_l] broadcast to the frames' batch dims (``tokens [..., L, C]``)."""
    return jnp.broadcast_to(instruction, tokens.shape[:-2] + jnp.shape(instruction)[-1:])


def retrieval_distance(bank, tokens, rows, take=None):
    """d = 1 - cos(q_t, k_row) [...]: how far the frames' mean-max keys (Eq. 1-2) are from the keys of the bank rows
    ``rows`` (the copy path's distance)."""
    keys = (take or _take)(bank.keys, jnp.asarray(rows, jnp.int32)).astype(jnp.float32)
    return 1.0 - jnp.sum(mean_max_key(tokens) * keys, axis=-1)


def retrieved_correction(bank, rows, take=None):
    """c_hat = a_hat - a0_hat [..., T_a, D_a]: what the retrieved step executed beyond the base policy there."""
    return row_actions(bank, rows, "executed", take) - row_actions(bank, rows, "base", take)


def copy_inputs(config: EFNConfig, bank, tokens, rows, take=None):
    """(c_hat, w) of the copy path (``efn_jax.learning.residual.Copy``; ``method.copy_path``), or (c_hat, None) where
    only the "correction" context reads c_hat, or (None, None)."""
    method = config.method
    if not (method.copy_path or uses_correction(config)):
        return None, None
    correction = retrieved_correction(bank, rows, take)
    if not method.copy_path:
        return correction, None
    if method.copy_d95 is None:
        raise ValueError("method.copy_path needs method.copy_d95, the bank's 95th-percentile retrieval distance "
                         "(training measures it: efn_jax.retrieval.retrieval.distance_percentile)")
    distance = retrieval_distance(bank, tokens, rows, take)
    return correction, residual_lib.copy_weight(distance, method.copy_d95, method.copy_lambda)


def context(config: EFNConfig, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None,
            take=None, instruction=None, memory=None, site=None) -> Context:
    """EFN's c_t: the current frame and a0 with the retrieved row's tokens and action (with
    ``experience_context="transition"`` also its successor's tokens and the ``instruction`` l, with "correction"
    what the retrieved step did beyond the base policy), and the copy path's inputs (``copy_inputs``). The previous
    step, ``memory`` and ``site`` are the baselines' inputs (``efn_jax.learners``), unused here."""
    base = base_action(latent_action, config)
    step = bank_rows(bank, rows, take, config.method.retrieved_action)
    correction, weight = copy_inputs(config, bank, tokens, rows, take)
    if not uses_transition(config):
        return Context(tokens, base, *step, ret_correction=correction, copy_weight=weight)
    instruction = broadcast_instruction(instruction, tokens)
    return Context(tokens, base, *step, row_tokens(bank, successor_rows(bank, rows, take), take), instruction,
                   ret_correction=correction, copy_weight=weight)


def _check_inputs(tokens, latent_action, config: EFNConfig) -> None:
    inputs = config.method.inputs
    if not inputs.retrieval:
        raise ValueError(f"config {config.name!r} trains learner {config.method.learner!r}: its actor reads "
                         f"{inputs.reads}, not EFN's retrieved experience, so act() cannot run it; act() serves EFN "
                         "policies (efn_jax.learners.frozen runs the others)")
    s = config.shapes
    if tokens.shape[-2:] != s.token_shape or latent_action.shape[-2:] != s.action_shape:
        raise ValueError(f"act expects tokens [..., {s.num_tokens}, {s.token_dim}] and latent_action "
                         f"[..., {s.action_tokens}, {s.action_dim}] (config {config.name!r}), got "
                         f"{tokens.shape} and {latent_action.shape}")


def act(params, bank, tokens, latent_action, instruction, rng, config: EFNConfig, deterministic: bool = True,
        retrieval_temperature: float | None = None, site=None):
    """One EFN decision: ``(corrected_latent_action [..., T_a, D_a] float32, ActInfo)``.

    ``params``: actor variables (or ``init_params``' full dict); ``bank``: an ``ExperienceBank``; ``rng``: one
    PRNG key (used by sampled retrieval and the sampled residual; ignored in value when ``deterministic``).
    ``config``, ``deterministic`` and ``retrieval_temperature`` are static (pass them as static arguments when you
    jit ``act`` itself). ``deterministic=True`` is the evaluation protocol: argmax retrieval and the squashed mean
    scale*tanh(mu). ``retrieval_temperature`` > 0 samples the retrieved row from softmax(s~/temperature) over the
    top-k instead (with the residual still as ``deterministic`` says). ``site`` (int32, the batch dims or a
    scalar; None: every rollout) restricts retrieval to the bank's rollouts of that deployment site.
    """
    tokens, latent_action = jnp.asarray(tokens, jnp.float32), jnp.asarray(latent_action, jnp.float32)
    _check_inputs(tokens, latent_action, config)
    instruction = broadcast_instruction(instruction, tokens)
    retrieval_rng, noise_rng = jax.random.split(rng)
    rcfg = config.retrieval
    if retrieval_temperature:
        rcfg = dataclasses.replace(rcfg, temperature=float(retrieval_temperature))
    found = retrieve(bank, mean_max_key(tokens), instruction, retrieval_rng, rcfg,
                     deterministic=deterministic and not retrieval_temperature, site=site)
    ctx = context(config, bank, tokens, latent_action, found.row, instruction=instruction)
    residual = jnp.where(found.valid[..., None, None], residual_of(params, ctx, config, deterministic, noise_rng), 0.0)
    info = ActInfo(row=found.row, successor=found.successor, prob=found.prob, valid=found.valid,
                   fallback=~found.valid, residual=residual,
                   residual_norm=jnp.sqrt(jnp.sum(jnp.square(residual), axis=(-2, -1))))
    return ctx.base_action + residual, info


def residual_of(params, ctx: Context, config: EFNConfig, deterministic: bool = True, rng=None):
    """Delta a [..., T_a, D_a] for the context ``ctx``: scale*tanh(mu) (``deterministic``), or a squashed sample
    drawn with ``rng`` (Sec. 3.3); with the copy path, mixed with the retrieved correction."""
    mean, log_std = policy_distribution(config, actor_variables(params), ctx)
    scale, copy = residual_lib.scale(config), residual_lib.copy_of(config, ctx)
    if deterministic:
        return residual_lib.deterministic(mean, scale, copy)
    return residual_lib.sample(mean, log_std, rng, scale, copy)[0]


_jit_act = jax.jit(act, static_argnames=("config", "deterministic", "retrieval_temperature"))


def make_act_fn(params, bank=None, config: EFNConfig | None = None):
    """``fn(tokens, latent_action, instruction, rng, deterministic=True, site=None) -> (corrected, ActInfo)``: ``act``
    jitted once and closed over ``params``/``bank``/``config``.

    ``params`` may be actor variables (then ``bank`` and ``config`` are required) or a ``LoadedPolicy`` from
    ``efn_jax.running.checkpoint.load_policy`` (its params, bank and config are used unless given). ``params`` and
    ``bank`` reach the compiled function as arguments, not as constants baked into the executable, so a large
    bank is not copied into it and one compilation serves every call with the same input shapes.
    """
    if hasattr(params, "params") and hasattr(params, "bank") and hasattr(params, "config"):
        bank = params.bank if bank is None else bank
        config = params.config if config is None else config
        params = params.params
    if bank is None or config is None:
        raise ValueError("make_act_fn needs a bank and a config (or a LoadedPolicy)")

    def act_fn(tokens, latent_action, instruction, rng, deterministic: bool = True, site=None):
        return _jit_act(params, bank, tokens, latent_action, instruction, rng, config=config,
                        deterministic=deterministic, site=site)

    return act_fn
