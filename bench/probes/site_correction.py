"""What a residual must do at a deployment site, measured without training (MJX, any device).

At the held-out sites, on the same reset keys:
* ``demonstrator``: the site demonstrator alone (``envs.base_policy.DEMONSTRATOR``: it knows the site's camera
  shift and has no perception errors), and the base controller that only knows the shift;
* ``ceiling S``: the base policy plus the privileged correction (demonstrator latent - a0) clipped to +-S per latent
  entry, for each S of ``--scales``: the most a residual of range S could add at these sites;
* ``part F of S`` / ``noise N at S``: that correction at the largest S scaled by each F of ``--fractions`` (a residual
  that learned a share of it), and with Gaussian noise of std N x S per latent entry added (``--noise``: a sampled
  residual's exploration);
* ``knn_correction`` / ``knn_copy``: non-parametric use of a bank of the demonstrator's episodes at the same sites,
  the nearest ``--k`` steps of the same task and site by mean-max or entity-order key: a0 plus their mean
  correction (executed - a0), or their mean executed action copied.

    python bench/probes/site_correction.py --suite object --episodes 256 --scales 0.5,1,2,4 --out /tmp/sc.json
"""
from __future__ import annotations

import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, held_out_sites, site_probe_parser, write_json  # noqa: E402
import envs  # noqa: E402
from envs.base_policy import DEMONSTRATOR, BasePolicy, ControllerConfig  # noqa: E402
from efn_jax.memory import demos  # noqa: E402
from efn_jax.memory.collect import run_episodes  # noqa: E402
from efn_jax.memory.keys import entity_key, mean_max_key  # noqa: E402
from efn_jax.metrics import summarize  # noqa: E402


KEYS = {"mean_max": mean_max_key, "entity": entity_key}


def knn_controller(bank, key_fn, k: int, copy: bool):
    """a0 + the mean correction of the ``k`` nearest stored steps of the env's task and site (or their mean executed
    action, ``copy``); the base action where there is none."""
    slots = jnp.arange(bank.capacity) // bank.slot_len
    row_task, row_site = bank.rollout_task[slots], bank.rollout_site[slots]
    keys = key_fn(bank.tokens.astype(jnp.float32))
    source = bank.executed if copy else bank.executed - bank.actions

    def control(env_state, base, memory, rng):
        cos = key_fn(env_state.obs) @ keys.T
        ok = bank.valid[None] & (row_task[None] == env_state.info["task_id"][:, None]) & \
            (row_site[None] == env_state.info["site"][:, None])
        top, rows = jax.lax.top_k(jnp.where(ok, cos, -jnp.inf), k)
        w = jnp.isfinite(top).astype(jnp.float32)[..., None, None]
        mean = jnp.sum(source[rows] * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
        found = w[:, 0] > 0
        return (jnp.where(found, mean, base) if copy else base + mean), memory, None

    return control


def main(argv=None) -> int:
    p = site_probe_parser(__doc__.split("\n")[0], 256, "8 episodes at one site, one scale, short episodes: a check")
    p.add_argument("--scales", default="0.5,1,2,4")
    p.add_argument("--k", type=int, default=4, help="nearest stored steps the kNN controllers average")
    p.add_argument("--fractions", default="", help="shares of the largest scale's correction, e.g. 0.25,0.5,0.75")
    p.add_argument("--noise", default="", help="noise std per latent entry, in units of the largest scale")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.scales, args.demos, args.sites = 8, "4", 1, 1
    sites, options = held_out_sites(args)
    spec = envs.spec(args.suite, sites=sites, **options)
    n, rows, t0 = args.episodes, {}, time.time()
    env, inner = spec.make_env(n), envs.make(args.suite, sites=sites, **options)
    run = lambda control: jax.jit(lambda r: run_episodes(env, spec.policy, control, None, n, spec.horizon, r,
                                                         record=False))(jax.random.key(args.seed))
    score = lambda eps: summarize(eps.success, eps.steps, eps.finished)
    rows["base"] = score(run(lambda s, b, m, r: (b, m, None)))
    latent_of = {name: BasePolicy(inner, config=c).latent_action for name, c in
                 (("demonstrator", DEMONSTRATOR), ("sees_site_only", ControllerConfig(sees_site=True)))}
    for name, latent in latent_of.items():
        rows[name] = score(run(lambda s, b, m, r, f=latent: (jax.vmap(f)(s, jax.random.split(r, n)), m, None)))
    for scale in (float(x) for x in args.scales.split(",")):
        def clipped(s, b, m, r, scale=scale):
            d = jax.vmap(latent_of["demonstrator"])(s, jax.random.split(r, n))
            return b + jnp.clip(d - b, -scale, scale), m, None
        rows[f"ceiling {scale:g}"] = score(run(clipped))
    top = max(float(x) for x in args.scales.split(","))
    for fraction in (float(x) for x in args.fractions.split(",") if x):
        def part(s, b, m, r, fraction=fraction):
            d = jax.vmap(latent_of["demonstrator"])(s, jax.random.split(r, n))
            return b + fraction * jnp.clip(d - b, -top, top), m, None
        rows[f"part {fraction:g} of {top:g}"] = score(run(part))
    for noise in (float(x) for x in args.noise.split(",") if x):
        def noisy(s, b, m, r, noise=noise):
            d = jax.vmap(latent_of["demonstrator"])(s, jax.random.split(r, n))
            eps = noise * top * jax.random.normal(jax.random.fold_in(r, 1), b.shape)
            return b + jnp.clip(d - b + eps, -top, top), m, None
        rows[f"noise {noise:g} at {top:g}"] = score(run(noisy))
    bank = demos.bank(spec, demos.per_site(spec, args.demos), seed=args.seed + 8)
    for key_name, key_fn in KEYS.items():
        for copy in (False, True):
            rows[f"knn_{'copy' if copy else 'correction'} {key_name}"] = score(
                run(knn_controller(bank, key_fn, 1 if copy else args.k, copy)))
    for name, r in rows.items():
        print(f"| {name} | {r['success']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}] |")
    print(f"{time.time() - t0:.0f} s on {device_name()}")
    if args.out:
        write_json(args.out, dict(device=device_name(), suite=args.suite, sites=list(sites), episodes=n,
                                  seed=args.seed, demos=args.demos, k=args.k, rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
