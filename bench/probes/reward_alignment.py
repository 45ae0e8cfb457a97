"""Does the dense reward (Eq. 13) prefer what succeeds on our suites? A check that needs no training.

Rolls out, on the same reset keys, (1) the frozen base policy, (2) an "oracle" base policy without its
systematic perception/placement errors and per-episode noise (what a perfect residual could reach), and (3)
the base policy plus a uniform random residual over the default range (what SAC executes early on), then scores
every decision step with the training reward: retrieval from the offline bank as in training (instruction
filter, efficiency prior, softmax sampling), s_next / s_cur / s_stay by Sinkhorn (``reward.step_similarities``),
Eq. 13. Reports per
controller: success, the mean per-step reward of an episode (its last step excluded: its next frame is the
reset frame), for successful and failed episodes, and the probability that a successful episode out-scores a
failed one (Mann-Whitney AUC; 0.5 = no preference); the same per term of Eq. 13 and similarity in the JSON
(``terms_success``, ``terms_failure``, ``auc_terms``).

``--base bc`` runs the same check on the learned base policy (``envs.make(suite, base="bc")``): the tokens every
step is scored on are then the BC network's last hidden tokens (the env stores them in ``state.obs`` whatever
controls it is sent), the offline bank is the BC base's (built from BC rollouts, ``envs.spec(suite, base="bc")``),
and the three controllers are:

  * base: the BC network alone;
  * oracle: the scripted controller the BC network was cloned from, ``envs.train_bc.DEMO_CONTROLLER``
    (systematic perception errors and premature release off; its per-episode grasp/placement noise and
    per-decision action noise kept, as in the demonstrations). It drives the BC env directly with its own control
    chunks (its own codec decodes its latent; nothing is encoded into BC's latent space, which BC's tanh decoder
    cannot invert), and its trajectories are scored on the BC tokens the env recorded. This is the simplest
    controller that is better than the BC base for the BC base's own reasons: the BC net's failures are imitation
    errors of exactly this demonstrator, so "BC without its errors" is the demonstrator;
  * base + uniform residual: the BC latent plus U(-s, s) per channel, s = the default preset's latent range before a run
    measures its decoder (``residual.scale``: its bound at the scripted codec's gain, 0.5; training on this base
    derives its own from BC's decoder), decoded by BC's action head. BC's latent is layer-normalised per action
    token (over its 16 channels: mean 0, variance 1), so the residual's std, 0.5 / sqrt(3) = 0.29, is 0.29 of
    the latent's.

    python bench/probes/reward_alignment.py --suite spatial --episodes 256 --out bench/results/reward_alignment.json
    python bench/probes/reward_alignment.py --suite spatial --episodes 16 --num_envs 16 --rollouts_per_task 4  # CPU
    python bench/probes/reward_alignment.py --base bc --suite spatial --episodes 48 --num_envs 48 --rollouts_per_task 12
    python bench/probes/reward_alignment.py --quick --out /tmp/reward_alignment.json     # 4 episodes, a check
    python bench/probes/reward_alignment.py --quick --base bc --out /tmp/reward_alignment_bc.json
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, scratch_dir, write_json  # noqa: E402
import envs  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax.learning import controllers  # noqa: E402
from efn_jax.learning import residual as residual_lib  # noqa: E402
from efn_jax.running import experiment  # noqa: E402
from efn_jax.learning.act import row_tokens  # noqa: E402
from efn_jax.memory.collect import run_episodes  # noqa: E402
from efn_jax.errors import UsageError  # noqa: E402
from efn_jax.memory.keys import mean_max_key  # noqa: E402
from efn_jax.metrics import wilson_interval  # noqa: E402
from efn_jax.retrieval.retrieval import retrieve  # noqa: E402
from efn_jax.learning.reward import shaped_reward, step_similarities  # noqa: E402


def noisy_controller(scale: float):
    def control(env_state, base, memory, rng):
        return base + jax.random.uniform(rng, base.shape, minval=-scale, maxval=scale), memory, None
    return control


def step_rewards(cfg, bank, policy, episodes, rng):
    """Eq. 13 for every recorded step t -> t+1: [E, T-1] rewards and the matching validity mask."""
    tokens = episodes.tokens  # [E, T, L, C]
    e, t = tokens.shape[:2]
    instruction = jax.vmap(policy.instruction)(episodes.task_id)
    cur, nxt = tokens[:, :-1], tokens[:, 1:]
    flat = cur.reshape((-1,) + cur.shape[2:])
    instr = jnp.repeat(instruction, t - 1, axis=0)
    got = retrieve(bank, mean_max_key(flat), instr, rng, cfg.retrieval)
    sims = step_similarities(flat, nxt.reshape(flat.shape), row_tokens(bank, got.row), row_tokens(bank, got.successor))
    s_next, s_cur, s_stay = sims
    reward, terms = shaped_reward(s_next, s_cur, s_stay, cfg.reward)
    valid = (jnp.arange(t - 1)[None, :] < episodes.steps[:, None] - 1) & got.valid.reshape(e, t - 1)
    parts = dict(s_next=s_next, s_cur=s_cur, s_stay=s_stay, p=s_next - s_cur,  # p: Eq. 13's progress, unclipped
                 **{f"r_{k}": v for k, v in terms._asdict().items()})
    return reward.reshape(e, t - 1), valid, {k: v.reshape(e, t - 1) for k, v in parts.items()}


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    diff = pos[:, None] - neg[None, :]
    return float(np.mean((diff > 0) + 0.5 * (diff == 0)))


def summarize(name, episodes, reward, valid, parts) -> dict:
    success = np.asarray(episodes.success)
    r, v = np.asarray(reward), np.asarray(valid)
    per_ep = (r * v).sum(1) / np.maximum(v.sum(1), 1)
    lo, hi = wilson_interval(int(success.sum()), len(success))
    row = dict(controller=name, episodes=len(success), success=100 * success.mean(), ci=[100 * lo, 100 * hi],
               reward=float(per_ep.mean()), reward_success=float(per_ep[success].mean()) if success.any() else None,
               reward_failure=float(per_ep[~success].mean()) if (~success).any() else None,
               auc_success_vs_failure=auc(per_ep[success], per_ep[~success]))
    row["terms"] = {k: float((np.asarray(x) * v).sum() / max(v.sum(), 1)) for k, x in parts.items()}
    # each term's per-episode mean, split by outcome, and its own success-vs-failure AUC (which term tracks success)
    term_ep = {k: np.round((np.asarray(x, np.float64) * v).sum(1) / np.maximum(v.sum(1), 1), 6)  # constant: ties
               for k, x in parts.items()}
    split = lambda mask: {k: float(x[mask].mean()) for k, x in term_ep.items()} if mask.any() else None
    row.update(terms_success=split(success), terms_failure=split(~success),
               auc_terms={k: auc(x[success], x[~success]) for k, x in term_ep.items()})
    return row, per_ep


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="spatial")
    p.add_argument("--base", choices=envs.BASES, default="scripted", help="the frozen base policy: scripted (the "
                   "scripted controller and scene encoder) or bc (the behaviour-cloned network and its tokens)")
    p.add_argument("--episodes", type=int, default=None, help="default 256 (quick: 4)")
    p.add_argument("--num_envs", type=int, default=None, help="default: --episodes (one wave)")
    p.add_argument("--rollouts_per_task", type=int, default=None, help="offline bank size (default: the preset's; "
                   "quick: 1)")
    p.add_argument("--bank_dir", default=None, help="offline bank (default: experiment.offline_bank's runs/banks/...;"
                   " quick: a temporary dir)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="4 episodes, a check of the script")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.quick:
        args.episodes = args.episodes or 4
        args.rollouts_per_task = args.rollouts_per_task or 1
        args.bank_dir = args.bank_dir or os.path.join(scratch_dir("efn-reward-alignment-bank-"), "bank")
    args.episodes = args.episodes or 256
    cfg = config_lib.default()
    if args.rollouts_per_task:  # keep training's ratio of filtered to stored rollouts per task (32 of 64)
        ratio = cfg.retrieval.top_n_rollouts / cfg.bank.rollouts_per_task
        cfg = cfg.replace(bank=dict(rollouts_per_task=args.rollouts_per_task),
                          retrieval=dict(top_n_rollouts=max(1, round(ratio * args.rollouts_per_task))))
    n = args.num_envs or args.episodes
    try:
        spec = envs.spec(args.suite, base=args.base)
    except ValueError as e:
        raise UsageError(str(e).splitlines()[0]) from None
    bank, _ = experiment.offline_bank(cfg, spec, args.bank_dir)
    horizon = spec.horizon
    base = controllers.base()
    noisy = (f"base + uniform residual +-{residual_lib.scale(cfg)}", {}, None,
             noisy_controller(residual_lib.scale(cfg)))
    # (name, envs.make overrides, the policy whose latent_action/decode drive the env (None: the env's base
    # policy), controller)
    if args.base == "scripted":
        oracle = envs.ControllerConfig(systematic_errors=0.0, grasp_noise=0.0, place_noise=0.0)
        runs = [("base", {}, None, base), ("oracle (no perception errors)", dict(controller=oracle), None, base),
                noisy]
    else:  # the BC env records BC tokens whatever drives it; the demonstrator drives it with its own controls
        from envs.train_bc import DEMO_CONTROLLER as oracle
        demonstrator = envs.make(args.suite, controller=oracle).base_policy
        runs = [("base", {}, None, base),
                ("oracle (the BC demonstrator, DEMO_CONTROLLER)", {}, demonstrator, base), noisy]
        runs = [(name, dict(overrides, base="bc"), driver, controller) for name, overrides, driver, controller in runs]
    rows, started = [], time.time()
    for name, overrides, driver, controller in runs:
        env = envs.make_batched(args.suite, n, **overrides)
        driver = driver or env.base_policy
        collect = jax.jit(lambda rng, env=env, driver=driver, controller=controller: run_episodes(
            env, driver, controller, (), n, horizon, rng))
        score = jax.jit(lambda b, e, rng, policy=env.base_policy: step_rewards(cfg, b, policy, e, rng))
        eps, rewards, valids, parts = [], [], [], []
        for wave in range(-(-args.episodes // n)):  # same reset keys for every controller
            key = jax.random.fold_in(jax.random.key(args.seed), wave)
            ep = collect(key)
            r, v, part = score(bank, ep, jax.random.fold_in(key, 1))
            eps.append(ep), rewards.append(r), valids.append(v), parts.append(part)
        cat = lambda xs: jnp.concatenate(xs)[:args.episodes]
        ep = eps[0]._replace(success=cat([e.success for e in eps]), steps=cat([e.steps for e in eps]))
        joined = {k: cat([p[k] for p in parts]) for k in parts[0]}
        row, _ = summarize(name, ep, cat(rewards), cat(valids), joined)
        rows.append(row)
        print(f"{name:<40s} success {row['success']:5.1f}%  reward/step {row['reward']:+.4f}  "
              f"(success {row['reward_success']}, failure {row['reward_failure']})  AUC {row['auc_success_vs_failure']:.3f}",
              flush=True)
        print("    " + "  ".join(f"{k} {v:+.4f}" for k, v in row["terms"].items()), flush=True)
    result = dict(device=device_name(), suite=args.suite, base=args.base, episodes=args.episodes,
                  bank_rollouts_per_task=cfg.bank.rollouts_per_task, seed=args.seed,
                  oracle_controller=dataclasses.asdict(oracle), residual_scale=residual_lib.scale(cfg), rows=rows,
                  wall_s=time.time() - started)
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    try:
        main()
    except UsageError as e:
        sys.exit(f"reward_alignment: {e}")
    sys.exit(0)
