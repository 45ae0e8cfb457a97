"""EFN actor and twin critic (paper App. B.3) in Flax linen, whose output the residual squash
(``efn_jax.learning.residual``) turns into Delta a.

Shapes (``config.shapes``): tokens ``[..., L, C]``, latent actions ``[..., T_a, D_a]``; any number of leading
batch dims (including none). Parameters are float32; the compute dtype is ``config.network.dtype``
(attention softmax, norms and the output heads run in float32).

Actor (App. B.3, "EFN policy network"): two MAP blocks pool the current and retrieved tokens into
``actor_latents`` vectors each; the current and retrieved latent-action tokens are projected to ``width``;
the projected current action tokens query the context [pooled current, pooled retrieved, retrieved action
tokens] (12 tokens for T_a = 4) through a multi-head attention with layer-normed q, k and v; a feed-forward
block with norm and dropout, an ``encoder_layers``-layer pre-norm Transformer encoder over the T_a tokens, and
a final LayerNorm + 3-layer MLP per token give the mean and log-std of the pre-tanh Gaussian over the residual.
Learned position embeddings mark the T_a query tokens and the three context segments (the paper does not say
how tokens are told apart; without them the cross-attention is blind to which segment a context token is from).

Critic (App. B.3, "actor--critic training"): MAP with one latent per view for the current and retrieved tokens,
mean-pooled corrected and retrieved action tokens each through a linear projection, the four vectors
concatenated, a float32 LayerNorm and an MLP to a scalar. ``TwinCritic`` holds two independent copies.

The baselines of App. B.4 reuse both networks with other context segments (``config.method.inputs``): ResAct
puts F_t - F_{t-1} and a_{t-1} where EFN puts F_hat and a_hat, and with ``method.state_inputs`` adds the
instruction l and the proprioception f_prop (one projected token each); R2A has no retrieved row and reads l,
f_prop and its retrieval context u_t, a network part of its own that the bank's rows it reads bring with them
(``Context.memory``, ``efn_jax.learners.r2a``); GC-TTT reads l and f_prop.
"""
from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from efn_jax.config import EFNConfig


def compute_dtype(config: EFNConfig):
    """The activation dtype named by ``config.network.dtype`` (parameters stay float32)."""
    return jnp.dtype(config.network.dtype)


def base_action(latent_action, config: EFNConfig):
    """The action the residual is added to: a^(0), or zeros for the direct-action ablation
    (``method.direct_action``)."""
    return jnp.zeros_like(latent_action) if config.method.direct_action else latent_action


class Context(NamedTuple):
    """The actor's and critics' inputs for one step (leading batch dims allowed): c_t of Sec. 3.3, built by the
    learner's ``context`` (``efn_jax.learners``; EFN's is ``efn_jax.act.context``). With
    ``method.experience_context="step"`` the 4-tuple of App. B.3 (the last two fields None); with ``"transition"`` also
    the retrieved step's successor F_hat+ and the instruction l, the inputs of Sec. 3.3-3.4 ("conditioned on the current
    context and the sampled experience (F_hat, a_hat, F_hat+)")."""

    tokens: jax.Array  # F_t [..., L, C]
    base_action: jax.Array  # a0_t [..., T_a, D_a] (zeros for the direct-action ablation)
    ret_tokens: jax.Array  # F_hat (or F_t - F_{t-1} for ResAct) [..., L, C]
    ret_action: jax.Array  # a_hat (or a_{t-1} for ResAct) [..., T_a, D_a]
    ret_next_tokens: jax.Array | None = None  # F_hat+ [..., L, C], the retrieved step's successor ("transition")
    instruction: jax.Array | None = None  # l [..., D_l] ("transition", and the baselines' e(l): ``reads_state``)
    # The bank's rows as a learner's own network part reads them (no batch dims: every query reads the same bank),
    # where ``inputs.bank_memory``: a pytree whose ``features(config, tokens, instruction, site)``, called inside the
    # actor's or critic's ``nn.compact``, adds that part's feature [..., width] (R2A's u_t)
    memory: Any = None
    site: jax.Array | None = None  # with ``memory``: the deployment site [...] int32 it keeps to (None: every row)
    ret_correction: jax.Array | None = None  # a_hat - a0_hat [..., T_a, D_a]: what the retrieved step did beyond
    # the base policy there (the "correction" context's input, and the copy path's correction)
    copy_weight: jax.Array | None = None  # [...] the copy path's weight exp(-lambda d / d95) (``method.copy_path``)


def uses_transition(config: EFNConfig) -> bool:
    """Whether the networks read F_hat+ and l (``method.experience_context`` "transition" or "correction", EFN
    only)."""
    return config.method.use_retrieval and config.method.experience_context in ("transition", "correction")


def uses_correction(config: EFNConfig) -> bool:
    """Whether the networks also read the retrieved step's correction a_hat - a0_hat and the frame difference
    F_hat - F_t (``method.experience_context == "correction"``, EFN only)."""
    return config.method.use_retrieval and config.method.experience_context == "correction"


def reads_retrieved(config: EFNConfig) -> bool:
    """Whether the context has the (F_hat, a_hat) slots: EFN's retrieved row, ResAct's (F_t - F_{t-1}, a_{t-1})."""
    return config.method.inputs.row_slots


def reads_state(config: EFNConfig) -> bool:
    """Whether the networks read App. B.4's state parts e(l) and f_prop: R2A, GC-TTT, ResAct with ``state_inputs``."""
    return config.method.inputs.state


def reads_instruction(config: EFNConfig) -> bool:
    """Whether ``Context.instruction`` is an input of the networks."""
    return uses_transition(config) or reads_state(config)


def _check_proprio(config: EFNConfig) -> None:
    bad = [i for i in config.method.proprio_tokens if not 0 <= i < config.shapes.num_tokens]
    if bad or not config.method.proprio_tokens:
        raise ValueError(f"method.proprio_tokens {config.method.proprio_tokens} must name tokens of the "
                         f"{config.shapes.num_tokens} per frame")


def proprio(tokens, proprio_tokens) -> jax.Array:
    """f_prop [..., P*C] float32: the tokens ``proprio_tokens`` of ``tokens [..., L, C]``, flattened."""
    picked = jnp.asarray(tokens, jnp.float32)[..., jnp.asarray(proprio_tokens, jnp.int32), :]
    return picked.reshape(picked.shape[:-2] + (-1,))


def _state_features(config: EFNConfig, cur_tokens, instruction, memory, site, dt):
    """The baselines' state segments, each [..., w]: e(l) and f_prop projected (``reads_state``), and the feature of
    the learner's own part over ``memory`` (``Context.memory``). Called inside an ``nn.compact`` method, whose module
    owns the layers made here."""
    if not reads_state(config):
        return []
    _check_proprio(config)
    w, idx = config.network.width, config.method.proprio_tokens
    feats = [nn.Dense(w, dtype=dt, name="instruction_proj")(instruction),
             nn.Dense(w, dtype=dt, name="proprio_proj")(proprio(cur_tokens, idx))]
    if config.method.inputs.bank_memory:
        feats.append(_memory(config, memory).features(config, cur_tokens, instruction, site).astype(dt))
    return feats


def _memory(config: EFNConfig, memory):
    if memory is None:
        raise ValueError(f"learner {config.method.learner!r} reads {config.method.inputs.reads}: its contexts need "
                         "the bank's rows (Context.memory; to initialise, its Learner's dummy_memory)")
    return memory


def policy_distribution(config: EFNConfig, actor_params, ctx: Context, rng=None, train: bool = False):
    """Pre-tanh Gaussian (mean, log_std) of pi(Delta a | c_t), each ``[..., T_a, D_a]``."""
    kwargs = {"rngs": {"dropout": rng}} if (train and config.network.dropout > 0) else {}
    return Actor(config).apply(actor_params, ctx.tokens, ctx.base_action, ctx.ret_tokens, ctx.ret_action,
                               ctx.ret_next_tokens, ctx.instruction, train=train, memory=ctx.memory, site=ctx.site,
                               ret_correction=ctx.ret_correction, **kwargs)


def policy_features(config: EFNConfig, actor_params, ctx: Context):
    """The actor's features before its output head (``actor_head``), [..., T_a, width] float32 (eval mode)."""
    return Actor(config).apply(actor_params, ctx.tokens, ctx.base_action, ctx.ret_tokens, ctx.ret_action,
                               ctx.ret_next_tokens, ctx.instruction, memory=ctx.memory, site=ctx.site,
                               ret_correction=ctx.ret_correction, features=True)


def _scaled_lecun(scale: float):
    """LeCun-normal init multiplied by ``scale`` (the near-zero mean head, so training starts at a^(0))."""
    base = nn.initializers.lecun_normal()
    return lambda key, shape, dtype=jnp.float32: scale * base(key, shape, dtype)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention: softmax(q k^T / sqrt(d_h)) v over ``num_heads`` heads, projected to ``width``.

    ``q_in [..., Tq, Dq]``, ``k_in``/``v_in [..., Tk, Dk]`` -> ``[..., Tq, width]``. Logits and softmax in float32.
    """

    width: int
    num_heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, q_in, k_in, v_in):
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads {self.num_heads}")
        head_dim = self.width // self.num_heads
        proj = lambda name: nn.DenseGeneral((self.num_heads, head_dim), dtype=self.dtype, name=name)
        q, k, v = proj("query")(q_in), proj("key")(k_in), proj("value")(v_in)
        logits = jnp.einsum("...qhd,...khd->...hqk", q, k, preferred_element_type=jnp.float32)
        weights = jax.nn.softmax(logits / math.sqrt(head_dim), axis=-1).astype(v.dtype)
        out = jnp.einsum("...hqk,...khd->...qhd", weights, v)
        return nn.DenseGeneral(self.width, axis=(-2, -1), dtype=self.dtype, name="out")(out)


class SwiGLU(nn.Module):
    """SwiGLU feed-forward (App. B.3): Dense to 2*hidden, split value/gate, value * SiLU(gate), Dense to ``width``."""

    width: int
    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        value, gate = jnp.split(nn.Dense(2 * self.hidden, dtype=self.dtype, name="wi")(x), 2, axis=-1)
        return nn.Dense(self.width, dtype=self.dtype, name="wo")(value * nn.silu(gate))


class MLPBlock(nn.Module):
    """Position-wise GELU MLP ``width -> hidden -> width`` with dropout (the Transformer feed-forward)."""

    width: int
    hidden: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool = False):
        h = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype, name="wi")(x))
        h = nn.Dropout(self.dropout)(h, deterministic=not train)
        return nn.Dense(self.width, dtype=self.dtype, name="wo")(h)


class MAPBlock(nn.Module):
    """Multihead Attention Pooling (App. B.3): ``num_latents`` learned seeds attend over the tokens.

    ``tokens [..., L, C] -> latents [..., num_latents, width]``, post-norm as in UniVLA's MAP block:
    X = F W_p; z = RMSNorm(s + Attn(s, X, X)); z = RMSNorm(z + SwiGLU(z)).
    """

    width: int
    num_heads: int
    num_latents: int
    ffn_hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens):
        seeds = self.param("seeds", nn.initializers.normal(0.02), (self.num_latents, self.width), jnp.float32)
        seeds = jnp.broadcast_to(seeds.astype(self.dtype), tokens.shape[:-2] + seeds.shape)
        x = nn.Dense(self.width, dtype=self.dtype, name="proj")(tokens)
        z = seeds + MultiHeadAttention(self.width, self.num_heads, self.dtype, name="attn")(seeds, x, x)
        z = nn.RMSNorm(dtype=self.dtype, name="attn_norm")(z)
        z = z + SwiGLU(self.width, self.ffn_hidden, self.dtype, name="ffn")(z)
        return nn.RMSNorm(dtype=self.dtype, name="ffn_norm")(z)


class EncoderLayer(nn.Module):
    """Pre-norm Transformer encoder layer: x += SelfAttn(LN(x)); x += MLP(LN(x))."""

    width: int
    num_heads: int
    ffn_hidden: int
    dropout: float
    dtype: Any

    @nn.compact
    def __call__(self, x, train: bool = False):
        h = nn.LayerNorm(dtype=self.dtype, name="attn_norm")(x)
        x = x + nn.Dropout(self.dropout)(
            MultiHeadAttention(self.width, self.num_heads, self.dtype, name="attn")(h, h, h), deterministic=not train)
        h = nn.LayerNorm(dtype=self.dtype, name="ffn_norm")(x)
        mlp = MLPBlock(self.width, self.ffn_hidden, self.dropout, self.dtype, name="ffn")
        return x + nn.Dropout(self.dropout)(mlp(h, train), deterministic=not train)


def _position_embedding(module: nn.Module, name: str, n: int, width: int, dtype):
    return module.param(name, nn.initializers.normal(0.02), (n, width), jnp.float32).astype(dtype)


class Actor(nn.Module):
    """EFN policy network (App. B.3): ``(F_t, a0_t, F_hat, a_hat) -> (mean, log_std)``, each ``[..., T_a, D_a]``.

    With ``uses_transition(config)`` the context gains two segments: F_hat+ pooled by the same MAP block as F_hat
    (``actor_latents`` tokens) and l projected to one token, so the cross-attention reads 3M + T_a + 1 tokens; with
    ``uses_correction(config)`` two more, F_hat - F_t pooled by that block and a_hat - a0_hat projected (T_a tokens):
    4M + 2 T_a + 1. The baselines' segments are in the module docstring. ``features=True`` returns the input of the
    output head ([..., T_a, width], float32), which ``actor_head`` maps to (mean, log_std).

    ``mean``/``log_std`` parameterise the pre-tanh Gaussian u ~ N(mean, exp(log_std)^2) of the residual
    Delta a = residual_scale * tanh(u) (Sec. 3.3); ``log_std`` is kept within (log_std_min, log_std_max) by
    ``bounded_log_std``.
    Dropout is active only with ``train=True`` (pass ``rngs={'dropout': key}``).
    """

    config: EFNConfig

    @nn.compact
    def __call__(self, cur_tokens, cur_action, ret_tokens, ret_action, ret_next_tokens=None, instruction=None,
                 train: bool = False, memory=None, site=None, features: bool = False, ret_correction=None):
        net = self.config.network
        dt, w, heads = compute_dtype(self.config), net.width, net.num_heads
        hidden = net.ffn_multiplier * w
        t_a = cur_action.shape[-2]
        transition, correction = uses_transition(self.config), uses_correction(self.config)
        cur_lat = MAPBlock(w, heads, net.actor_latents, hidden, dt, name="map_cur")(cur_tokens)
        parts = [cur_lat]
        if reads_retrieved(self.config):
            map_ret = MAPBlock(w, heads, net.actor_latents, hidden, dt, name="map_ret")
            views = [ret_tokens] + ([ret_next_tokens] if transition else []) + \
                ([ret_tokens - cur_tokens] if correction else [])
            # the retrieved views through one pooling: [..., V, M, w]
            pooled = map_ret(jnp.stack(views, axis=-3)) if len(views) > 1 else map_ret(ret_tokens)[..., None, :, :]
            parts += [pooled[..., 0, :, :], nn.Dense(w, dtype=dt, name="ret_action_proj")(ret_action)]
            if transition:
                projected = nn.Dense(w, dtype=dt, name="instruction_proj")(instruction)
                parts += [pooled[..., 1, :, :], projected[..., None, :]]
            if correction:
                parts += [pooled[..., 2, :, :], nn.Dense(w, dtype=dt, name="correction_proj")(ret_correction)]
        cur_a = nn.Dense(w, dtype=dt, name="cur_action_proj")(cur_action)
        parts += [f[..., None, :] for f in _state_features(self.config, cur_tokens, instruction, memory, site, dt)]
        segments = _position_embedding(self, "context_segments", len(parts), w, dt)
        context = jnp.concatenate([p + segments[i] for i, p in enumerate(parts)], axis=-2)  # [..., 2M + T_a, w]
        x = cur_a + _position_embedding(self, "query_pos", t_a, w, dt)
        x = x + MultiHeadAttention(w, heads, dt, name="cross_attn")(
            nn.LayerNorm(dtype=dt, name="q_norm")(x),
            nn.LayerNorm(dtype=dt, name="k_norm")(context),
            nn.LayerNorm(dtype=dt, name="v_norm")(context))
        h = MLPBlock(w, hidden, net.dropout, dt, name="cross_ffn")(nn.LayerNorm(dtype=dt, name="ffn_norm")(x), train)
        x = x + nn.Dropout(net.dropout)(h, deterministic=not train)
        for i in range(net.encoder_layers):
            x = EncoderLayer(w, heads, hidden, net.dropout, dt, name=f"encoder_{i}")(x, train)
        x = nn.LayerNorm(dtype=dt, name="out_norm")(x)
        layers = _head_layers(self.config)
        if features:
            if self.is_initializing():  # the head's parameters are part of the actor's whatever is returned
                _apply_head(self.config, [layer(name=name) for name, layer in layers], x)
            return x.astype(jnp.float32)
        return _apply_head(self.config, [layer(name=name) for name, layer in layers], x)


HEAD_LAYERS = ("head_0", "head_1", "mean", "log_std")  # the actor's output head (GC-TTT adapts these alone)


def _head_layers(config: EFNConfig):
    """(name, Dense factory) of the output head: a 3-layer MLP per token, two hidden GELU layers, then the mean and
    log-std output layers (float32)."""
    net, dt = config.network, compute_dtype(config)
    out = lambda scale, **kw: functools.partial(nn.Dense, config.shapes.action_dim, dtype=jnp.float32,
                                                kernel_init=_scaled_lecun(scale), **kw)
    return [("head_0", functools.partial(nn.Dense, net.head_hidden, dtype=dt)),
            ("head_1", functools.partial(nn.Dense, net.head_hidden, dtype=dt)),
            ("mean", out(net.mean_init_scale)),
            ("log_std", out(LOG_STD_INIT_SCALE, bias_init=nn.initializers.constant(
                log_std_bias(net.init_log_std, net.log_std_min, net.log_std_max))))]


LOG_STD_INIT_SCALE = 1e-3  # the log-std head starts near its bias (the initial exploration), not at it


def bounded_log_std(raw, low: float, high: float):
    """The log-std head's output kept within (low, high) by a smooth bound that passes a gradient everywhere:
    low + softplus(raw - low) - softplus(raw - high), about ``raw`` inside the range. A hard clip would pass none
    once the head reaches a bound, where the temperature's pull for more entropy had left it, and it would stay."""
    return low + jax.nn.softplus(raw - low) - jax.nn.softplus(raw - high)


def log_std_bias(target: float, low: float, high: float) -> float:
    """The raw value whose ``bounded_log_std`` is ``target`` (clamped into the open range), by bisection."""
    bound = lambda x: low + np.logaddexp(0.0, x - low) - np.logaddexp(0.0, x - high)
    target = min(max(target, low + 1e-3), high - 1e-3)
    lo, hi = low - 50.0, high + 50.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if bound(mid) < target else (lo, mid)
    return float(0.5 * (lo + hi))


def _apply_head(config: EFNConfig, layers, x):
    """(mean, log_std) of the head ``layers`` (callables in ``HEAD_LAYERS`` order) on features ``x``."""
    net = config.network
    for layer in layers[:2]:
        x = nn.gelu(layer(x))
    x = x.astype(jnp.float32)
    return layers[2](x), bounded_log_std(layers[3](x), net.log_std_min, net.log_std_max)


def actor_head(config: EFNConfig, head_params: dict, features):
    """(mean, log_std) of the actor's output head with parameters ``head_params`` ({name: {kernel, bias}} of
    ``HEAD_LAYERS``) on ``features`` (``policy_features``): ``Actor`` = ``actor_head`` after ``policy_features``."""
    layers = [lambda x, f=factory, p=head_params[name]: f().apply({"params": p}, x)
              for name, factory in _head_layers(config)]
    return _apply_head(config, layers, features)


class Critic(nn.Module):
    """One Q-network (App. B.3): ``(F_t, F_hat, a_t = a0 + Delta a, a_hat) -> Q [...]`` float32; with
    ``uses_transition(config)`` also F_hat+ (pooled by F_hat's MAP block) and l (a linear projection). The baselines'
    inputs are in the module docstring (without a retrieved row: F_t, a_t and their state segments)."""

    config: EFNConfig

    @nn.compact
    def __call__(self, cur_tokens, ret_tokens, corrected_action, ret_action, ret_next_tokens=None, instruction=None,
                 memory=None, site=None, ret_correction=None):
        net = self.config.network
        dt, w = compute_dtype(self.config), net.width
        hidden = net.ffn_multiplier * w
        retrieved = reads_retrieved(self.config)
        feats = [MAPBlock(w, net.num_heads, net.critic_latents, hidden, dt, name="map_cur")(cur_tokens).mean(-2)]
        if retrieved:
            map_ret = MAPBlock(w, net.num_heads, net.critic_latents, hidden, dt, name="map_ret")
            feats.append(map_ret(ret_tokens).mean(-2))
        feats.append(nn.Dense(w, dtype=dt, name="action_proj")(jnp.mean(corrected_action, axis=-2)))
        if retrieved:
            feats.append(nn.Dense(w, dtype=dt, name="ret_action_proj")(jnp.mean(ret_action, axis=-2)))
        if uses_transition(self.config):
            feats += [map_ret(ret_next_tokens).mean(-2), nn.Dense(w, dtype=dt, name="instruction_proj")(instruction)]
        if uses_correction(self.config):
            feats += [map_ret(ret_tokens - cur_tokens).mean(-2),
                      nn.Dense(w, dtype=dt, name="correction_proj")(jnp.mean(ret_correction, axis=-2))]
        feats += _state_features(self.config, cur_tokens, instruction, memory, site, dt)
        x = nn.LayerNorm(dtype=jnp.float32, name="norm")(jnp.concatenate(feats, axis=-1).astype(jnp.float32))
        for i in range(2):
            x = nn.Dense(net.head_hidden, dtype=dt, name=f"mlp_{i}")(x)
            if net.critic_layer_norm:  # bounds the features the value head reads, so Q cannot run away with them
                x = nn.LayerNorm(dtype=jnp.float32, name=f"mlp_norm_{i}")(x.astype(jnp.float32))
            x = nn.gelu(x)
        return nn.Dense(1, dtype=jnp.float32, name="q")(x.astype(jnp.float32))[..., 0]


class TwinCritic(nn.Module):
    """Two independent critics (a vmapped parameter axis of size 2): ``-> q [2, ...]``."""

    config: EFNConfig

    @nn.compact
    def __call__(self, cur_tokens, ret_tokens, corrected_action, ret_action, ret_next_tokens=None, instruction=None,
                 memory=None, site=None, ret_correction=None):
        twin = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                       in_axes=None, out_axes=0, axis_size=2)
        return twin(self.config, name="critics")(cur_tokens, ret_tokens, corrected_action, ret_action,
                                                 ret_next_tokens, instruction, memory, site, ret_correction)


# --------------------------------------------------------------------------- parameters

def dummy_inputs(config: EFNConfig, batch_shape: tuple[int, ...] = ()):
    """Zero ``(tokens, action)`` arrays of the config's shapes (float32) for init and benchmarks."""
    s = config.shapes
    return (jnp.zeros(batch_shape + s.token_shape, jnp.float32), jnp.zeros(batch_shape + s.action_shape, jnp.float32))


def dummy_context(config: EFNConfig, batch_shape: tuple[int, ...] = (), memory=None) -> Context:
    """A zero ``Context`` of the config's inputs: F_hat+ and l when ``uses_transition``, l when ``reads_state``, and
    ``memory`` (a learner's zero bank rows: ``Learner.dummy_memory``) where the networks read the bank's rows."""
    tokens, action = dummy_inputs(config, batch_shape)
    instruction = jnp.zeros(batch_shape + (config.shapes.instruction_dim,), jnp.float32)
    if uses_transition(config):
        return Context(tokens, action, tokens, action, tokens, instruction,
                       ret_correction=action if uses_correction(config) else None)
    if not reads_retrieved(config):
        if config.method.inputs.bank_memory:
            _memory(config, memory)
        return Context(tokens, action, None, None, None, instruction, memory)
    return Context(tokens, action, tokens, action, None, instruction if reads_state(config) else None)


@functools.partial(jax.jit, static_argnums=0)
def init_actor(config: EFNConfig, rng, memory=None) -> dict:
    """Flax variables of ``Actor(config)`` (float32), for ``Actor(config).apply``; ``memory`` as ``dummy_context``'s."""
    ctx = dummy_context(config, memory=memory)
    return Actor(config).init(rng, ctx.tokens, ctx.base_action, ctx.ret_tokens, ctx.ret_action, ctx.ret_next_tokens,
                              ctx.instruction, memory=ctx.memory, ret_correction=ctx.ret_correction)


@functools.partial(jax.jit, static_argnums=0)
def init_critic(config: EFNConfig, rng, memory=None) -> dict:
    """Flax variables of ``TwinCritic(config)`` (float32, a leading axis of 2 on every leaf)."""
    ctx = dummy_context(config, memory=memory)
    return TwinCritic(config).init(rng, ctx.tokens, ctx.ret_tokens, ctx.base_action, ctx.ret_action,
                                   ctx.ret_next_tokens, ctx.instruction, ctx.memory, ret_correction=ctx.ret_correction)


def init_params(config: EFNConfig, rng, memory=None) -> dict:
    """``{'actor': variables, 'critic': variables}``: Flax variable dicts for ``Actor(config).apply`` and
    ``TwinCritic(config).apply`` (``memory`` as ``dummy_context``'s). ``abstract_params(config)`` gives the shapes
    without allocating."""
    actor_rng, critic_rng = jax.random.split(rng)
    return {"actor": init_actor(config, actor_rng, memory), "critic": init_critic(config, critic_rng, memory)}


def abstract_params(config: EFNConfig, memory=None) -> dict:
    """``init_params``'s tree as ``jax.ShapeDtypeStruct`` leaves (``jax.eval_shape``: nothing is allocated)."""
    return jax.eval_shape(lambda rng: init_params(config, rng, memory), jax.random.key(0))


def param_count(tree) -> int:
    """Number of scalars in a pytree of arrays (or ``jax.ShapeDtypeStruct``)."""
    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


def param_bytes(tree, dtype=None) -> int:
    """Bytes of a pytree of arrays, as stored (``dtype=None``) or if every leaf were cast to ``dtype``."""
    size = lambda x: jnp.dtype(dtype if dtype is not None else x.dtype).itemsize
    return sum(math.prod(x.shape) * size(x) for x in jax.tree.leaves(tree))
