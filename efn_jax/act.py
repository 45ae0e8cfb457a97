"""``act``: one EFN decision (Sec. 3.2-3.3, App. B.3) as a pure, jittable function of arrays.

    q_t = mean_max_key(F_t)                                  (Eq. 1-2)
    (row, prob) = retrieve(bank, q_t, l, rng)                 (Sec. 3.2, 3.4: instruction filter, efficiency
                                                                prior, top-k, softmax(s~/tau) or argmax)
    (mu, log sigma) = Actor(F_t, a0_t, F_hat, a_hat)          (App. B.3)
    Delta a = scale tanh(mu)  (deterministic)  or  scale tanh(u), u ~ N(mu, sigma^2)   (Sec. 3.3)
    a_t = a0_t + Delta a

No Python side effects and no host callbacks: call it inside your own ``jax.jit`` / ``vmap`` / ``lax.scan``
control loop and apply your frozen ``decode`` to the result. ``tokens [..., L, C]``, ``latent_action
[..., T_a, D_a]`` and ``instruction [..., D_l]`` share any leading batch dims (none for one env); one
unbatched instruction is broadcast to the batch. With an empty
bank or no retrieval candidate the residual is zero (the base action is returned) and ``info.fallback`` is
True. ``config.sac.direct_action`` (ablation) replaces a0 by zeros, so the actor's output is the whole action.
A ResAct-style policy (``config.sac.use_retrieval=False``) is refused with a ValueError: its actor reads other inputs.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from efn_jax.config import EFNConfig
from efn_jax.keys import mean_max_key
from efn_jax.networks import Actor, base_action, deterministic_residual, sample_residual
from efn_jax.retrieval import retrieve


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


def retrieved_context(bank, rows):
    """(F_hat [..., L, C], a_hat [..., T_a, D_a]) of the retrieved rows, float32."""
    return bank.tokens[rows].astype(jnp.float32), bank.actions[rows].astype(jnp.float32)


def _check_inputs(tokens, latent_action, config: EFNConfig) -> None:
    if not config.sac.use_retrieval:
        raise ValueError(f"config {config.name!r} is a ResAct-style policy (sac.use_retrieval=False): its actor reads "
                         "the token difference and the previous action, not retrieved experience, so act() cannot "
                         "run it; act() serves EFN policies")
    s = config.shapes
    if tokens.shape[-2:] != s.token_shape or latent_action.shape[-2:] != s.action_shape:
        raise ValueError(f"act expects tokens [..., {s.num_tokens}, {s.token_dim}] and latent_action "
                         f"[..., {s.action_tokens}, {s.action_dim}] (config {config.name!r}), got "
                         f"{tokens.shape} and {latent_action.shape}")


def act(params, bank, tokens, latent_action, instruction, rng, config: EFNConfig, deterministic: bool = True):
    """One EFN decision: ``(corrected_latent_action [..., T_a, D_a] float32, ActInfo)``.

    ``params``: actor variables (or ``init_params``' full dict); ``bank``: an ``ExperienceBank``; ``rng``: one
    PRNG key (used by sampled retrieval and the sampled residual; ignored in value when ``deterministic``).
    ``config`` and ``deterministic`` are static (pass them as static arguments when you jit ``act`` itself).
    ``deterministic=True`` is the evaluation protocol: argmax retrieval and the squashed mean scale*tanh(mu).
    """
    tokens, latent_action = jnp.asarray(tokens, jnp.float32), jnp.asarray(latent_action, jnp.float32)
    _check_inputs(tokens, latent_action, config)
    a0 = base_action(latent_action, config)
    instruction = jnp.broadcast_to(instruction, tokens.shape[:-2] + jnp.shape(instruction)[-1:])
    retrieval_rng, noise_rng = jax.random.split(rng)
    found = retrieve(bank, mean_max_key(tokens), instruction, retrieval_rng, config.retrieval,
                     deterministic=deterministic)
    ret_tokens, ret_action = retrieved_context(bank, found.row)
    mean, log_std = Actor(config).apply(actor_variables(params), tokens, a0, ret_tokens, ret_action)
    scale = config.network.residual_scale
    if deterministic:
        residual = deterministic_residual(mean, scale)
    else:
        residual = sample_residual(mean, log_std, noise_rng, scale)[0]
    residual = jnp.where(found.valid[..., None, None], residual, 0.0)
    info = ActInfo(row=found.row, successor=found.successor, prob=found.prob, valid=found.valid,
                   fallback=~found.valid, residual=residual,
                   residual_norm=jnp.sqrt(jnp.sum(jnp.square(residual), axis=(-2, -1))))
    return a0 + residual, info


_jit_act = jax.jit(act, static_argnames=("config", "deterministic"))


def make_act_fn(params, bank=None, config: EFNConfig | None = None):
    """``fn(tokens, latent_action, instruction, rng, deterministic=True) -> (corrected, ActInfo)``: ``act``
    jitted once and closed over ``params``/``bank``/``config``.

    ``params`` may be actor variables (then ``bank`` and ``config`` are required) or a ``LoadedPolicy`` from
    ``efn_jax.checkpoint.load_policy`` (its params, bank and config are used unless given). ``params`` and
    ``bank`` reach the compiled function as arguments, not as constants baked into the executable, so a large
    bank is not copied into it and one compilation serves every call with the same input shapes.
    """
    if hasattr(params, "params") and hasattr(params, "bank") and hasattr(params, "config"):
        bank = params.bank if bank is None else bank
        config = params.config if config is None else config
        params = params.params
    if bank is None or config is None:
        raise ValueError("make_act_fn needs a bank and a config (or a LoadedPolicy)")

    def act_fn(tokens, latent_action, instruction, rng, deterministic: bool = True):
        return _jit_act(params, bank, tokens, latent_action, instruction, rng, config=config,
                        deterministic=deterministic)

    return act_fn
