"""Can the EFN actor read a site's correction from its retrieved experience? Distillation of the teacher, no RL.

At the training sites (one task), with a bank of ``--demos`` site demonstrations at every site: episodes of the base
policy plus a random share (0 to 1, per episode) of the teacher's correction (the site demonstrator's latent action
minus a0; DAgger-like states between the base's and the demonstrator's), recording what the actor reads at every
decision (F_t, a0_t, the row retrieval returns at the episode's site, and the row it returns with every site's bank
relabelled as another site's) and the teacher's correction. The actor of ``--preset`` (with ``--set``) is fit to the
correction by mean squared error in the unit range (Adam), and its held-out error is reported with the real rows,
with another site's rows and with the current frame as the retrieved context: only a network that reads the bank
does better with the real rows. The fit actor, frozen, then runs at the held-out sites with ``--eval_demos``
demonstrations per task and site (``efn_jax.dependence``'s variants, the same episodes in every row).

    python bench/probes/site_bc.py --steps 3000 --out bench/results/site_bc_cpu.json
    python bench/probes/site_bc.py --set method.experience_context=correction --set method.copy_path=true ...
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

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, write_json  # noqa: E402
import envs  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax import controllers, demos, dependence, residual, sac  # noqa: E402
from efn_jax.learning.act import context, residual_of  # noqa: E402
from efn_jax.memory.collect import run_episodes  # noqa: E402
from efn_jax.evaluation.evaluator import Evaluator, retrieval_quality  # noqa: E402
from efn_jax.running.calibration import derive_copy_distance, derive_residual  # noqa: E402
from efn_jax.memory.keys import mean_max_key  # noqa: E402
from efn_jax.metrics import intervals_disjoint, summarize  # noqa: E402
from efn_jax.learning.networks import init_actor, policy_distribution  # noqa: E402
from efn_jax.retrieval import retrieve  # noqa: E402


def recording_controller(config, bank, other, policy, teacher, num_envs: int, params=None):
    """Records the actor's inputs and the teacher's correction at every decision. Executes a0 + share * (teacher -
    a0), the share drawn per env and episode start, or with ``params`` the fit actor's deterministic residual
    (DAgger: the teacher labels the student's own states)."""

    def control(env_state, base, share, rng):
        teach = jax.vmap(teacher)(env_state, jax.random.split(rng, num_envs)) - base
        instruction = jax.vmap(policy.instruction)(env_state.info["task_id"])
        key, site = mean_max_key(env_state.obs), env_state.info["site"]
        found = retrieve(bank, key, instruction, rng, config.retrieval, deterministic=True, site=site)
        elsewhere = retrieve(other, key, instruction, rng, config.retrieval, deterministic=True, site=site)
        share = jnp.where(env_state.info["steps"] == 0, jax.random.uniform(jax.random.fold_in(rng, 1), share.shape),
                          share)
        record = dict(tokens=env_state.obs, base=base, row=found.row, other_row=elsewhere.row,
                      valid=found.valid & elsewhere.valid, target=teach, task=env_state.info["task_id"])
        if params is None:
            return base + share[:, None, None] * teach, share, record
        ctx = context(config, bank, env_state.obs, base, found.row, instruction=instruction)
        own = jnp.where(found.valid[:, None, None], residual_of(params, ctx, config), 0.0)
        return base + own, share, record

    return control


def record(config, spec, bank, episodes: int, seed: int, params=None) -> tuple[dict, float]:
    """The actor's inputs and the teacher's correction at every decision of ``episodes`` episodes (host arrays),
    and the share of them that succeeded."""
    other = dependence.other_site(bank)
    env, policy = spec.make_env(episodes), spec.policy
    control = recording_controller(config, bank, other, policy, spec.demonstrator, episodes, params)
    ep = jax.jit(lambda rng: run_episodes(env, policy, control, jnp.zeros(episodes), episodes, spec.horizon, rng,
                                          record=False))(jax.random.key(seed))
    info = jax.tree.map(lambda x: np.asarray(jnp.swapaxes(x, 0, 1)), ep.info)  # [E, T, ...]
    keep = (np.arange(spec.horizon)[None, :] < np.asarray(ep.steps)[:, None]) & info["valid"]
    return {k: v[keep] for k, v in info.items() if k != "valid"}, float(np.mean(ep.success))


def fit(config, bank, policy, data: dict, steps: int, batch: int, lr: float, seed: int, params=None):
    """(actor parameters fit to the teacher's correction, from ``params`` when given; held-out MSE by retrieved
    context; zero-prediction MSE)."""
    n = len(data["row"])
    order = np.random.default_rng(seed).permutation(n)
    held, train = order[: n // 10], order[n // 10:]
    instruction = lambda b: jax.vmap(policy.instruction)(b["task"])

    def distance(params, ctx, target):
        return jnp.mean(sac.teacher_loss(sac.teacher_error(config, policy_distribution(config, params, ctx), ctx,
                                                           target)))

    def loss(params, b, rows):
        return distance(params, context(config, bank, b["tokens"], b["base"], rows, instruction=instruction(b)),
                        b["target"])

    def current_frame(params, b):
        return distance(params, controllers.current_frame_context(config, b["tokens"], b["base"], instruction(b)),
                        b["target"])

    params = init_actor(config, jax.random.key(seed)) if params is None else params
    opt = optax.adam(lr)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, b):
        value, grads = jax.value_and_grad(loss)(params, b, b["row"])
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    take = lambda idx: {k: jnp.asarray(v[idx]) for k, v in data.items()}
    held_batch = take(held)
    evaluate = jax.jit(lambda p: dict(real=loss(p, held_batch, held_batch["row"]),
                                      other_site=loss(p, held_batch, held_batch["other_row"]),
                                      current_frame=current_frame(p, held_batch)))
    rng = np.random.default_rng(seed + 7)
    for i in range(steps):
        params, opt_state, value = step(params, opt_state, take(rng.choice(train, batch)))
        if (i + 1) % max(1, steps // 5) == 0:
            held_loss = {k: round(float(v), 5) for k, v in evaluate(params).items()}
            print(f"  step {i + 1}: train {float(value):.5f}  held-out {held_loss}", flush=True)
    scale = residual.scale(config)
    zero = float(np.mean(np.square(np.clip(data["target"][held], -scale, scale) / scale)))
    return params, {k: float(v) for k, v in evaluate(params).items()}, zero


def frozen_at_held_out_sites(config, params, args) -> dict:
    """The fit actor frozen at the held-out sites: ``efn_jax.dependence``'s variants on the same episodes."""
    spec = envs.spec(args.suite, args.task, sites=envs.HELD_OUT_SITES)
    bank = demos.bank(spec, demos.per_site(spec, args.eval_demos), args.seed + 40_000)
    evaluator = Evaluator(spec.make_env(args.wave_envs), spec.policy, config, params, args.wave_envs, spec.horizon)
    rng = jax.random.key(args.seed)
    rows = {}
    for name, (method, variant, truth) in dependence.variant_banks(bank, spec, jax.random.fold_in(rng, 1)).items():
        run = evaluator.run(method, variant, rng, task_ids=spec.task_ids, episodes_per_task=args.episodes,
                            grow=False, row_task=truth)
        rows[name] = dict(summarize(run.success, run.steps, run.finished), retrieval=retrieval_quality(run.retrieval))
    rows["real_disjoint"] = {k: intervals_disjoint(rows["real"], v) for k, v in rows.items()
                             if k not in ("real", "real_disjoint")}
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="object")
    p.add_argument("--task", default="red_cube_to_tray")
    p.add_argument("--preset", default="sites_cpu")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--demos", type=int, default=2, help="demonstrations per training site")
    p.add_argument("--record_episodes", type=int, default=1024)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--dagger", type=int, default=0, help="rounds of the student's own states labelled by the teacher")
    p.add_argument("--eval_demos", type=int, default=8)
    p.add_argument("--episodes", type=int, default=256, help="evaluation episodes per row")
    p.add_argument("--wave_envs", type=int, default=256)
    p.add_argument("--seed", type=int, default=1000, help="evaluation seed; the data seed is 0")
    p.add_argument("--out", default=None)
    p.add_argument("--quick", action="store_true", help="a few episodes and fit steps, one DAgger round: a check")
    args = p.parse_args(argv)
    if args.quick:
        args.demos, args.eval_demos, args.record_episodes, args.episodes = 1, 1, 4, 4
        args.steps, args.batch, args.dagger, args.wave_envs = 5, 16, 1, 4
    started = time.time()
    config = config_lib.override(config_lib.get_preset(args.preset), args.set)
    spec = envs.spec(args.suite, args.task, sites=envs.TRAIN_SITES)
    bank = demos.bank(spec, demos.per_site(spec, args.demos), seed=7)
    config = derive_copy_distance(derive_residual(config, spec, bank), bank)
    data, share_success = record(config, spec, bank, args.record_episodes, seed=0)
    print(f"recorded {len(data['row'])} decisions ({100 * share_success:.1f}% of the episodes succeeded)", flush=True)
    params, held, zero = fit(config, bank, spec.policy, data, args.steps, args.batch, args.lr, seed=0)
    print(f"held-out teacher MSE (unit range): {held}; predicting zero: {zero:.5f}", flush=True)
    rounds = []
    for r in range(args.dagger):
        more, student_success = record(config, spec, bank, args.record_episodes, seed=r + 1, params=params)
        data = {k: np.concatenate([data[k], more[k]]) for k in data}
        params, held, zero = fit(config, bank, spec.policy, data, args.steps, args.batch, args.lr, seed=r + 1,
                                 params=params)
        rounds.append(dict(student_success=student_success, decisions=len(data["row"]), held_out_mse=held))
        print(f"DAgger round {r + 1}: the student succeeded in {100 * student_success:.1f}% at the training sites; "
              f"held-out MSE {held}", flush=True)
    frozen = frozen_at_held_out_sites(config, params, args)
    for name, r in frozen.items():
        if name != "real_disjoint":
            print(f"| {name} | {r['success']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}] |")
    result = dict(device=device_name(), args=vars(args), decisions=len(data["row"]), held_out_mse=held,
                  zero_mse=zero, dagger=rounds, frozen=frozen, wall_s=round(time.time() - started, 1))
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
