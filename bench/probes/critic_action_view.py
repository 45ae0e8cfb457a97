"""How much of the executed control can the EFN critic see? Regression of a control-only Q, two codecs.

The paper's critic mean-pools the action tokens over T_a before a linear projection (App. B.3). What that
pooled vector holds about the executed control depends on the codec: with one embedding E shared by every
action token (ENV_VERSION 5, envs/codec.py) it holds the chunk's mean control exactly; with one random E_t
per token (ENV_VERSION <= 4) it does not. This fits the real ``TwinCritic`` by MSE (Adam, the SAC learning rate)
to a Q that depends only on the chunk's mean control, Q = -|mean_t c_t - g|^2 / ctrl_dim, on latent chunks
a0 + Delta a, with a0 the encoding of random controls and Delta a uniform over the residual range (SAC's
early exploration), and reports R^2 on held-out chunks, plus the alignment of the critic's action gradient,
decoded into control space, with the true gradient of Q.

    python bench/probes/critic_action_view.py --steps 1500 --out bench/results/critic_action_view.json
    python bench/probes/critic_action_view.py --quick --out /tmp/critic_action_view.json    # check of the script
"""
from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, write_json, write_text  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax.learning import residual as residual_lib  # noqa: E402
from efn_jax.learning import sac  # noqa: E402
from efn_jax.learning.networks import Context, init_critic  # noqa: E402
from envs.codec import LATENT_GAIN, LatentCodec  # noqa: E402


class PerTokenCodec(LatentCodec):
    """The ENV_VERSION <= 4 codec: one random orthonormal embedding per action token."""

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        mats = [np.linalg.qr(rng.standard_normal((self.action_dim, self.ctrl_dim)))[0].T
                for _ in range(self.action_tokens)]
        object.__setattr__(self, "_embed", np.stack(mats).astype(np.float32))


def batch(codec: LatentCodec, cfg, goal, rng, n: int):
    """Latent chunks, contexts and the control-only Q target."""
    s = cfg.shapes
    c_rng, r_rng, t_rng = jax.random.split(rng, 3)
    controls = jax.random.uniform(c_rng, (n, s.action_tokens, codec.ctrl_dim), minval=-0.5, maxval=0.5)
    scale = residual_lib.scale(cfg)
    residual = jax.random.uniform(r_rng, (n,) + s.action_shape, minval=-scale, maxval=scale)
    executed = codec.encode(controls) + residual
    mean_control = codec.decode(executed).mean(axis=1)
    q = -jnp.sum(jnp.square(mean_control - goal), -1) / codec.ctrl_dim
    tokens = jax.random.normal(t_rng, (n,) + s.token_shape)
    ctx = Context(tokens, executed, tokens, jnp.zeros((n,) + s.action_shape))
    return ctx, q, mean_control


def fit(codec: LatentCodec, cfg, steps: int, batch_size: int, seed: int, held_out: int = 4096):
    goal = jnp.full((codec.ctrl_dim,), 0.1)
    params = init_critic(cfg, jax.random.key(seed))
    opt = optax.adam(cfg.sac.critic_lr)
    opt_state = opt.init(params)
    zero = jnp.zeros((batch_size,) + cfg.shapes.action_shape)

    def loss(p, ctx, q):
        return jnp.mean(jnp.square(sac.q_values(cfg, p, ctx, zero) - q[None]))

    @jax.jit
    def step(p, o, rng):
        ctx, q, _ = batch(codec, cfg, goal, rng, batch_size)
        value, grads = jax.value_and_grad(loss)(p, ctx, q)
        updates, o = opt.update(grads, o, p)
        return optax.apply_updates(p, updates), o, value

    rng = jax.random.key(seed + 1)
    for _ in range(steps):
        rng, sub = jax.random.split(rng)
        params, opt_state, _ = step(params, opt_state, sub)

    ctx, q, mean_control = batch(codec, cfg, goal, jax.random.key(seed + 2), held_out)
    pred = jnp.min(sac.q_values(cfg, params, ctx, jnp.zeros_like(ctx.base_action)), axis=0)
    r2 = 1.0 - float(jnp.mean(jnp.square(pred - q)) / jnp.var(q))
    # the critic's gradient in latent space, decoded into per-step control changes, against the true gradient
    grad_latent = jax.grad(lambda a: jnp.sum(jnp.min(sac.q_values(cfg, params, ctx._replace(base_action=a),
                                                                  jnp.zeros_like(a)), axis=0)))(ctx.base_action)
    grad_control = jnp.einsum("ntd,tcd->ntc", grad_latent, codec.embedding)  # control change per step
    true = jnp.broadcast_to((-2.0 * (mean_control - goal))[:, None, :], grad_control.shape)
    cos = jnp.sum(grad_control * true, axis=(1, 2)) / (
        jnp.linalg.norm(grad_control.reshape(len(q), -1), axis=-1) * jnp.linalg.norm(true.reshape(len(q), -1), axis=-1)
        + 1e-12)
    return dict(r2=r2, grad_cosine=float(jnp.mean(cos)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=None, help="Adam steps (default 1500; quick: 20)")
    p.add_argument("--batch", type=int, default=None, help="default 256 (quick: 32)")
    p.add_argument("--held_out", type=int, default=None, help="held-out chunks (default 4096; quick: 256)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a few steps, for a check of the script")
    p.add_argument("--out", default=None, help="JSON output")
    p.add_argument("--md", default=None, help="Markdown table output")
    args = p.parse_args(argv)
    q = args.quick
    args.steps = args.steps or (20 if q else 1500)
    args.batch = args.batch or (32 if q else 256)
    args.held_out = args.held_out or (256 if q else 4096)
    cfg = config_lib.default()
    s = cfg.shapes
    common = dict(action_tokens=s.action_tokens, ctrl_dim=4, action_dim=s.action_dim, scale=LATENT_GAIN)
    rows = []
    lines = [f"device {device_name()}; default critic, {args.steps} Adam steps of batch {args.batch}", "",
             "| codec | held-out R^2 of Q | cos(critic's action gradient, true gradient), control space |",
             "|---|---|---|"]
    print("\n".join(lines), flush=True)
    for name, codec in (("shared embedding (ENV_VERSION 5)", LatentCodec(**common)),
                        ("one embedding per token (ENV_VERSION <= 4)", PerTokenCodec(**common))):
        row = dict(codec=name, **fit(codec, cfg, args.steps, args.batch, args.seed, args.held_out))
        rows.append(row)
        lines.append(f"| {name} | {row['r2']:.3f} | {row['grad_cosine']:.3f} |")
        print(lines[-1], flush=True)
    write_json(args.out, dict(device=device_name(), steps=args.steps, batch=args.batch, seed=args.seed, rows=rows))
    write_text(args.md, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
