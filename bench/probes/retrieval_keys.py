"""Which retrieval key finds the stored step whose gripper-to-target relation matches the current one? (MJX)

A bank of site demonstrations (``efn_jax.memory.demos``) at the first ``--sites`` held-out sites, and the base policy's
episodes there as queries; both record the true xyz of the current stage's target object relative to the gripper at
every step. For each key, every query step retrieves its nearest stored step of the same task and site (argmax of
the key cosine), and the probe reports how far that step's relation is from the query's (median and mean, cm), next
to the closest any stored step of the group comes (the bank's own limit). Keys: the paper's mean-max fusion (Eq.
1-2), the tokens in entity order (every token l2-normalised, concatenated: which entity is where is kept), and the
entity-order key restricted to the gripper, the objects' relation to it and the fingers (tokens 0, 9-13).

    python bench/probes/retrieval_keys.py --suite object --demos 4 --episodes 128 --out /tmp/keys.json
"""
from __future__ import annotations

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, held_out_sites, site_probe_parser, write_json  # noqa: E402
import envs  # noqa: E402
from envs import scene  # noqa: E402
from efn_jax.memory.collect import run_episodes  # noqa: E402
from efn_jax.memory.keys import entity_key, mean_max_key  # noqa: E402

RELATION_TOKENS = [0, 9, 10, 11, 12, 13]


KEYS = {"mean_max": lambda t: np.asarray(mean_max_key(jnp.asarray(t))),
        "entity": lambda t: np.asarray(entity_key(jnp.asarray(t))),
        "entity_relations": lambda t: np.asarray(entity_key(jnp.asarray(t[:, RELATION_TOKENS])))}


def relation(state):
    """The current stage's target object's xyz relative to the gripper (m), one env."""
    obj = jnp.maximum(state.info["target_obj"][0], 0)
    return scene.object_pos(state.pipeline_state)[obj] - scene.gripper_pos(state.pipeline_state)


def steps_of(episodes):
    """(tokens [S, L, C], relation [S, 3], task [S], site [S]) of every recorded step."""
    t = episodes.tokens.shape[1]
    alive = np.arange(t)[None] < np.asarray(episodes.steps)[:, None]
    per_step = lambda x: np.repeat(np.asarray(x)[:, None], t, 1)[alive]
    return (np.asarray(episodes.tokens)[alive], np.asarray(episodes.info).transpose(1, 0, 2)[alive],
            per_step(episodes.task_id), per_step(episodes.site))


def main(argv=None) -> int:
    p = site_probe_parser(__doc__.split("\n")[0], 128, "one site, 8 episodes, short episodes: a check")
    p.add_argument("--queries", type=int, default=3000, help="query steps sampled")
    args = p.parse_args(argv)
    if args.quick:
        args.demos, args.episodes, args.sites, args.queries = 1, 8, 1, 100
    t0 = time.time()
    sites, options = held_out_sites(args)
    spec = envs.spec(args.suite, sites=sites, **options)
    n = len(spec.task_ids) * args.sites * max(2 * args.demos, 8)

    def recorder(latent_of, num):
        def control(env_state, base, memory, rng):
            latent = base if latent_of is None else jax.vmap(latent_of)(env_state, jax.random.split(rng, num))
            return latent, memory, jax.vmap(relation)(env_state)
        return control

    demo_env, query_env = spec.make_env(n), spec.make_env(args.episodes)
    demo_eps = jax.jit(lambda r: run_episodes(demo_env, spec.policy, recorder(spec.demonstrator, n), None, n,
                                              spec.horizon, r))(jax.random.key(args.seed + 8))
    query_eps = jax.jit(lambda r: run_episodes(query_env, spec.policy, recorder(None, args.episodes), None,
                                               args.episodes, spec.horizon, r))(jax.random.key(args.seed))
    # the bank: the first ``demos`` successful demonstrations of each task and site
    ok, task, site = (np.asarray(x) for x in (demo_eps.success, demo_eps.task_id, demo_eps.site))
    keep, seen = np.zeros(n, bool), {}
    for e in np.flatnonzero(ok):
        g = (int(task[e]), int(site[e]))
        seen[g] = seen.get(g, 0) + 1
        keep[e] = seen[g] <= args.demos
    bank = jax.tree.map(lambda x: x[keep] if getattr(x, "shape", ())[:1] == (n,) else x, demo_eps)
    bank = bank._replace(info=np.asarray(demo_eps.info)[:, keep])
    d_tok, d_rel, d_task, d_site = steps_of(bank)
    q_tok, q_rel, q_task, q_site = steps_of(query_eps)
    pick = np.random.default_rng(0).choice(len(q_tok), min(args.queries, len(q_tok)), replace=False)
    same = (q_task[pick][:, None] == d_task[None]) & (q_site[pick][:, None] == d_site[None])
    dist_all = np.linalg.norm(q_rel[pick][:, None] - d_rel[None], axis=-1)
    best = np.where(same, dist_all, np.inf).min(axis=1)
    rows = {"closest stored step": dict(median_cm=100 * float(np.median(best)), mean_cm=100 * float(np.mean(best)))}
    for name, key in KEYS.items():
        cos = np.where(same, key(q_tok[pick]) @ key(d_tok).T, -np.inf)
        d = dist_all[np.arange(len(pick)), np.argmax(cos, axis=1)]
        rows[name] = dict(median_cm=100 * float(np.median(d)), mean_cm=100 * float(np.mean(d)))
    print(f"{args.suite}: {len(d_tok)} stored steps ({args.demos} demonstrations per task and site, {args.sites} "
          f"sites), {len(pick)} query steps of the base policy")
    for name, r in rows.items():
        print(f"| {name} | {r['median_cm']:.1f} | {r['mean_cm']:.1f} |")
    print(f"{time.time() - t0:.0f} s on {device_name()}")
    if args.out:
        write_json(args.out, dict(device=device_name(), suite=args.suite, sites=list(sites), demos=args.demos,
                                  episodes=args.episodes, seed=args.seed, stored_steps=len(d_tok),
                                  query_steps=len(pick), rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
