"""Can the EFN actor represent the corrective residual from its own inputs? Behaviour cloning, no RL.

Rolls out the privileged corrective residual of ``bench/probes/residual_ceiling.py`` (it reads the true object and
region positions), records the EFN's inputs at every decision (tokens F_t, base action a0_t, the bank row that
deterministic retrieval returns) with the corrective residual as the target, fits the actor's squashed mean
``scale * tanh(mu)`` to it by mean squared error (Adam), and evaluates the cloned actor through
``efn_jax.learning.controllers.efn`` (``efn_jax.act``, the frozen evaluation path) against the base policy on fresh reset
keys. The actor sees only
what EFN sees: if the clone recovers most of the corrective gap, the inputs and the network suffice and what is
missing is the RL signal; if it does not, the inputs or the network are the bottleneck.

    python bench/probes/residual_bc.py --suite spatial --episodes 256 --eval_episodes 256 --steps 3000
    python bench/probes/residual_bc.py --quick --out /tmp/residual_bc.json     # tiny sizes, a check of the script
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # bench/, for _util
sys.path.insert(0, HERE)  # bench/probes/, for residual_ceiling
from _util import device_name, scratch_dir, write_json  # noqa: E402
import envs  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax.learning import controllers  # noqa: E402
from efn_jax.learning import residual as residual_lib  # noqa: E402
from efn_jax.running import experiment  # noqa: E402
from efn_jax.learning.act import bank_rows  # noqa: E402
from efn_jax.memory.collect import run_episodes  # noqa: E402
from efn_jax.memory.keys import mean_max_key  # noqa: E402
from efn_jax.learning.networks import Actor, init_actor  # noqa: E402
from efn_jax.learning.residual import deterministic as deterministic_residual  # noqa: E402
from efn_jax.retrieval.retrieval import retrieve  # noqa: E402
from residual_ceiling import corrective_controller, success_row  # noqa: E402


def recording_controller(cfg, bank, policy, corrective):
    """The corrective controller, also returning the EFN inputs and the target residual of every decision."""
    def control(env_state, base, memory, rng):
        executed, memory, _ = corrective(env_state, base, memory, rng)
        instruction = jax.vmap(policy.instruction)(env_state.info["task_id"])
        found = retrieve(bank, mean_max_key(env_state.obs), instruction, rng, cfg.retrieval, deterministic=True)
        return executed, memory, dict(tokens=env_state.obs, base=base, row=found.row, valid=found.valid,
                                      target=executed - base)
    return control


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="spatial")
    p.add_argument("--episodes", type=int, default=None, help="corrective episodes recorded (one wave; default "
                   "256, quick: 4)")
    p.add_argument("--eval_episodes", type=int, default=None, help="evaluation episodes (one wave; default 256, "
                   "quick: 4)")
    p.add_argument("--caps", default="0.012/0.02", help="GRASP_CAP/PLACE_CAP of the corrective residual (m)")
    p.add_argument("--steps", type=int, default=None, help="Adam steps (default 3000; quick: 5)")
    p.add_argument("--batch", type=int, default=None, help="default 256 (quick: 8)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--rollouts_per_task", type=int, default=None, help="offline bank size, experiment.offline_bank's "
                   "recipe (default 16; quick: 1)")
    p.add_argument("--bank_dir", default=None, help="offline bank (default: experiment.offline_bank's runs/banks/...;"
                   " quick: a temporary dir)")
    p.add_argument("--seed", type=int, default=3, help="data seed; evaluation uses seed + 1")
    p.add_argument("--quick", action="store_true", help="tiny sizes, a check of the script")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    q = args.quick
    args.episodes = args.episodes or (4 if q else 256)
    args.eval_episodes = args.eval_episodes or (4 if q else 256)
    args.steps = args.steps or (5 if q else 3000)
    args.batch = args.batch or (8 if q else 256)
    args.rollouts_per_task = args.rollouts_per_task or (1 if q else 16)
    if q and args.bank_dir is None:
        args.bank_dir = os.path.join(scratch_dir("efn-residual-bc-bank-"), "bank")
    cfg = config_lib.default()
    ratio = cfg.retrieval.top_n_rollouts / cfg.bank.rollouts_per_task  # keep training's filtered share (32 of 64)
    cfg = cfg.replace(bank=dict(rollouts_per_task=args.rollouts_per_task),
                      retrieval=dict(top_n_rollouts=max(1, round(ratio * args.rollouts_per_task))))
    started = time.time()
    spec = envs.spec(args.suite)
    bank, _ = experiment.offline_bank(cfg, spec, args.bank_dir)
    horizon = spec.horizon
    grasp, place = (float(x) for x in args.caps.split("/"))

    env, policy = spec.make_env(args.episodes), spec.policy
    corrective = corrective_controller(policy, grasp, place, residual_lib.scale(cfg))
    record = jax.jit(lambda b, rng: run_episodes(env, policy, recording_controller(cfg, b, policy, corrective), (),
                                                 args.episodes, horizon, rng, record=False))
    ep = record(bank, jax.random.key(args.seed))
    info = jax.tree.map(lambda x: np.asarray(jnp.swapaxes(x, 0, 1)), ep.info)  # [E, T, ...]
    taken = np.arange(horizon)[None, :] < np.asarray(ep.steps)[:, None]
    keep = taken & info["valid"]
    data = {k: v[keep] for k, v in info.items() if k != "valid"}
    n = len(data["row"])
    print(f"recorded {n} decisions from {args.episodes} corrective episodes "
          f"({100 * float(np.mean(ep.success)):.1f}% success) in {time.time() - started:.0f} s", flush=True)

    order = np.random.default_rng(args.seed).permutation(n)
    held = order[: n // 10]
    fit = order[n // 10:]
    scale = residual_lib.scale(cfg)
    actor = Actor(cfg)

    def predict(params, batch):
        mean, _ = actor.apply(params, batch["tokens"], batch["base"], *bank_rows(bank, batch["row"]))
        return deterministic_residual(mean, scale)

    def loss(params, batch):
        return jnp.mean(jnp.square(predict(params, batch) - batch["target"]))

    params = init_actor(cfg, jax.random.key(args.seed))
    opt = optax.adam(args.lr)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, batch):
        value, grads = jax.value_and_grad(loss)(params, batch)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    take = lambda idx: {k: v[idx] for k, v in data.items()}
    held_batch = take(held)
    held_loss = jax.jit(loss)
    zero_mse = float(np.mean(np.square(held_batch["target"])))
    rng = np.random.default_rng(args.seed + 7)
    for i in range(args.steps):
        params, opt_state, value = step(params, opt_state, take(rng.choice(fit, args.batch)))
        if (i + 1) % max(1, args.steps // 5) == 0:
            print(f"  step {i + 1}: train mse {float(value):.2e}  held-out mse "
                  f"{float(held_loss(params, held_batch)):.2e}  (predicting zero: {zero_mse:.2e})", flush=True)
    held_mse = float(held_loss(params, held_batch))

    eval_env = spec.make_env(args.eval_episodes)
    rows = []
    for name, control in [("base", controllers.base()),
                          (f"corrective {args.caps}", corrective_controller(policy, grasp, place, scale)),
                          ("EFN actor cloned", controllers.efn(policy, cfg, params, bank))]:
        run = jax.jit(lambda rng, control=control: run_episodes(eval_env, policy, control, (), args.eval_episodes,
                                                               horizon, rng, record=False))
        rows.append(success_row(name, run(jax.random.key(args.seed + 1))))
    result = dict(device=device_name(), suite=args.suite, args=vars(args),
                  decisions=n, held_out_mse=held_mse, zero_mse=zero_mse, rows=rows, wall_s=time.time() - started)
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
    sys.exit(0)
