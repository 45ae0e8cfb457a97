"""The GC-TTT-style residual (App. B.4): a goal-conditioned residual on App. B.4's state [f_vis, f_prop, e(l)],
pre-trained with SAC like the others, whose output head is adapted by behaviour cloning before every evaluation
episode on the transitions of its replay D (``efn_jax.gcttt``: the model and the adaptation)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from efn_jax import controllers, growth
from efn_jax import gcttt as gcttt_model
from efn_jax.act import residual_of
from efn_jax.collect import append_episodes, run_episodes
from efn_jax.learners.base import Learner, state_instruction
from efn_jax.networks import Context, base_action

REPLAY_STREAM = 30_000  # the key stream of the pre-trained policy's replay rollouts (beside training's own)


def context(config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None,
            instruction=None, memory=None, site=None) -> Context:
    """The state alone: F_t, a0_t and e(l) (``bank``, ``rows`` and the previous step unused)."""
    return Context(tokens, base_action(latent_action, config), None, None, None,
                   state_instruction(config, tokens, instruction))


def pretrained(policy, config, params, deterministic: bool = True):
    """The pre-trained residual, not adapted: a0 + scale*tanh(mu(s_t, g)), or (not ``deterministic``) a residual
    sampled from pi(. | s_t, g), as during its training."""

    def control(env_state, base_latent, memory, rng):
        ctx = context(config, None, env_state.obs, jnp.asarray(base_latent, jnp.float32), None,
                      instruction=controllers.instructions(policy, env_state))
        executed = ctx.base_action + residual_of(params, ctx, config, deterministic, rng)
        return executed, memory, controllers.eval_info(executed)

    return control


def adapted(policy, config, params):
    """The residual with each env's head as ``prepare`` adapted it for the episode (``memory.adapted``)."""

    def control(env_state, base_latent, memory, rng):
        ctx = context(config, None, env_state.obs, jnp.asarray(base_latent, jnp.float32), None,
                      instruction=controllers.instructions(policy, env_state))
        executed = ctx.base_action + gcttt_model.residual(config, params, memory.adapted, ctx)
        return executed, memory, controllers.eval_info(executed)

    return control


def prepare(policy, config, params, replay: gcttt_model.Replay):
    """The test-time training before the episodes: every env's head adapted from the pre-trained one on the
    transitions of ``replay`` (D) that its first frame and goal select (``gcttt.adapt_wave``); the pre-trained
    weights never change, so the next episode starts from them again."""

    def run(env_state, memory, rng):
        heads = gcttt_model.adapt_wave(config, params, replay, env_state.obs, controllers.instructions(policy, env_state))
        return memory._replace(adapted=heads)

    return run


def branch(policy, config, args, bank):
    """The adapted residual and its test-time training on the checkpoint's replay D (``args["bank"]``)."""
    replay = gcttt_model.replay(args["bank"], config.sac.gamma)
    return adapted(policy, config, args["params"]), prepare(policy, config, args["params"], replay)


def replay_bank(config, spec, offline, params):
    """The offline replay D "collected during pre-training" (App. B.4), as a bank: the offline bank's rollouts and
    ``gcttt.replay_rollouts_per_task`` rollouts per task and site (on average) of the pre-trained policy sampling its
    residual as SAC's behaviour policy does, every finished one kept (their executed latent actions are the
    behaviour-cloning targets)."""
    g = config.gcttt
    n = g.replay_rollouts_per_task * len(spec.task_ids) * spec.num_sites
    if n == 0:
        return offline
    env, policy = spec.make_env(n), spec.policy
    run = jax.jit(lambda p, rng: run_episodes(env, policy, pretrained(policy, config, p, deterministic=False),
                                              (), n, spec.horizon, rng))
    episodes = run(params, jax.random.key(config.train.seed + REPLAY_STREAM))
    bank = growth.starting_bank(offline, max_vol=g.replay_rollouts_per_task, num_suite_tasks=len(spec.task_ids),
                                slot_len=spec.horizon, num_sites=spec.num_sites, seed=config.train.seed)
    return jax.jit(append_episodes, static_argnums=2)(bank, episodes, policy, episodes.finished)


LEARNER = Learner(name="gcttt", style="GC-TTT-style", train_flag="--method gcttt", context=context,
                  frozen=lambda policy, config, params, bank: pretrained(policy, config, params),
                  branch=branch, export_args=lambda baseline: dict(params=baseline.params, bank=baseline.bank),
                  adapted_params=lambda args: args["params"], export_bank=replay_bank)
