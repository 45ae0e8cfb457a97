"""How much can a residual of the default range add to the frozen base policy? A check that needs no training.

A privileged corrective residual knows the true position of the current stage's object (before the grasp) or
region (while holding) and shifts the base policy's servo target from the believed point towards it: the
correction (true - believed) is capped in norm (``GRASP_CAP/PLACE_CAP`` in m), spread evenly over the T_a
control steps of the chunk, encoded with the frozen codec and clipped to the EFN's residual range
(+-``residual.scale`` of the default preset per latent entry). Success of the base policy and of each capped corrective
residual on the same reset keys; the gap is an upper bound of what a learned residual can reach here.

    python bench/probes/residual_ceiling.py --suite spatial --episodes 128 --caps 0.012/0.02 0.018/0.024
    python bench/probes/residual_ceiling.py --suite spatial --controller align_tol=0.006 rise_xy=0.012 ...  # old gates
    python bench/probes/residual_ceiling.py --quick --out /tmp/residual_ceiling.json      # 4 episodes, a check
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, write_json  # noqa: E402
import envs  # noqa: E402
from envs import scene  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax.learning import controllers  # noqa: E402
from efn_jax.learning import residual as residual_lib  # noqa: E402
from efn_jax.memory.collect import run_episodes  # noqa: E402
from efn_jax.metrics import summarize  # noqa: E402


def _cap_norm(x, cap):
    norm = jnp.linalg.norm(x)
    return x * jnp.minimum(1.0, cap / jnp.maximum(norm, 1e-9))


def corrective_controller(policy, grasp_cap: float, place_cap: float, residual_scale: float):
    """A controller (``efn_jax.memory.collect.run_episodes``) adding the privileged, capped correction to the base latent
    action."""
    steps = policy.shapes.action_tokens

    def residual(data, info):
        belief = policy._perceive(data, info)  # the current stage's object and region, and where it believes them
        to_object = scene.object_pos(data)[belief["obj"]][:2] - belief["p_hat"]
        to_region = scene.region_pos(data)[belief["reg"], :2] - belief["r_hat"]
        error = jnp.where(belief["held"], _cap_norm(to_region, place_cap), _cap_norm(to_object, grasp_cap))
        moves = jnp.broadcast_to(error / (scene.MOVE_SCALE * steps), (steps, 2))
        return policy.encode(jnp.concatenate([moves, jnp.zeros((steps, 2))], axis=-1))

    def control(env_state, base, memory, rng):
        delta = jnp.clip(jax.vmap(residual)(env_state.pipeline_state, env_state.info), -residual_scale, residual_scale)
        return base + delta, memory, None

    return control


def success_row(name: str, ep, prefix: str = "") -> dict:
    """Success % with its 95% Wilson interval and the mean steps of the successful episodes; printed too."""
    s = summarize(ep.success, ep.steps)
    print(f"{prefix}{name:<32s} success {s['success']:5.1f}% [{s['ci_low']:.1f}, {s['ci_high']:.1f}]  "
          f"steps {s['steps']:5.1f}", flush=True)
    return dict(controller=name, success=s["success"], ci=[s["ci_low"], s["ci_high"]], steps=s["steps"])


def parse_controller(items) -> envs.ControllerConfig:
    fields = [f.name for f in dataclasses.fields(envs.ControllerConfig)]
    kwargs = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in fields:
            raise SystemExit(f"unknown controller field {name!r}; valid: {', '.join(fields)}")
        kwargs[name] = float(value)
    return envs.ControllerConfig(**kwargs)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="spatial")
    p.add_argument("--episodes", type=int, default=None, help="one wave of this many envs (default 128; quick: 4)")
    p.add_argument("--caps", nargs="*", default=["0.012/0.02"], help="GRASP_CAP/PLACE_CAP in m")
    p.add_argument("--controller", nargs="*", default=[], metavar="FIELD=VALUE", help="ControllerConfig overrides")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="4 episodes, a check of the script")
    p.add_argument("--out", default=None, help="write the rows as JSON")
    args = p.parse_args(argv)
    args.episodes = args.episodes or (4 if args.quick else 128)
    controller = parse_controller(args.controller)
    env = envs.make_batched(args.suite, args.episodes, controller=controller)  # the base policy of this controller
    policy = env.base_policy
    scale = residual_lib.scale(config_lib.default())
    horizon = envs.spec(args.suite).horizon
    runs = [("base", controllers.base())]
    for cap in args.caps:
        grasp, place = (float(x) for x in cap.split("/"))
        runs.append((f"corrective {grasp * 1e3:g} mm / {place * 1e3:g} mm", corrective_controller(policy, grasp, place, scale)))
    rows = []
    for name, control in runs:
        started = time.time()
        collect = jax.jit(lambda rng, control=control: run_episodes(env, policy, control, (), args.episodes, horizon, rng,
                                                                   record=False))
        rows.append(success_row(name, collect(jax.random.key(args.seed)), prefix=f"{args.suite} "))
        print(f"    ({time.time() - started:.0f} s)", flush=True)
    result = dict(device=device_name(), suite=args.suite, episodes=args.episodes,
                  seed=args.seed, controller=dataclasses.asdict(controller), residual_scale=scale, rows=rows)
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
    sys.exit(0)
