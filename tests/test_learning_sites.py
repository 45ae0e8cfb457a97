"""A learning test of the experience mechanism: at deployment sites the frame cannot tell apart, the frozen EFN must
succeed with its site's experience and fail without it.

The toy task is ``test_learning``'s point mass with one change: every episode runs at a *site* whose camera sees the
point displaced by a site-specific shift d_s (|d_s| = SHIFT, a direction drawn per site). The frozen tokens encode
the perceived position p + d_s, and the base policy steps towards its goal from there, K * (goal - p - d_s), so it
converges d_s away from the goal and mostly fails. Nothing in a frame reveals d_s: the same perceived point is seen
at every site. The experience of a site does: its bank holds that site's successful demonstrations (the base policy
with the shift removed), whose actions and successor frames lead where the base policy does not go.

EFN trains across TRAIN_SITES with each env retrieving its own site's rollouts (the bank's per-rollout site and
``info['site']``), then, frozen, runs at HELD_OUT_SITES it never trained on, with a bank of those sites'
demonstrations: its own site's (``real``), another held-out site's (``other_site``, the sites relabelled cyclically)
and none (``empty``: the base action). Learning to correct from the frame alone is impossible here (each direction
of shift is as likely), so EFN beats the base policy only by reading its retrieved experience, and only with the
right site's. The test asserts that the real bank beats the base policy, the relabelled bank and the empty bank by
more than both 95% Wilson half-widths (512 episodes each).

Measured on this configuration (2 CPU cores, ~60 s a run, JAX 0.10.2, 2026-12-20; success % real / other_site /
base): the "transition" context (F_hat, a_hat, F_hat+, l; the ``sites`` preset's) seeds 0, 1, 2: 73.6 / 42.2 / 22.3,
73.6 / 40.8 / 28.1, 81.1 / 55.9 / 23.4, every seed passing. More demonstrations of the site help (seed 0, mean
stored per task and site -> success): 0 -> 22.3, 0.6 -> 47.7, 1.4 -> 51.8, 3.4 -> 58.0, 7 -> 60.5, 14 -> 57.4,
30 -> 74.4. The frozen EFN's *own* successful rollouts do not reliably (``growth_curve``): from 4 demonstrations per
task and site, six waves of success-only growth end at 45.1% (seed 0, from 58.0), 63.1% (seed 1, from 47.9, with
74.8 on the way) and 43.6% (seed 2, from 53.1); the test of it is an expected failure until they do.
The relabelled bank beats the base policy too: the base policy stalls d_s from its goal, and any residual that moves
it on lets it cross the success disc now and then.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

import test_learning as toy
from efn_jax.evaluation import dependence, live_growth
from efn_jax.learning import controllers
from efn_jax.memory import bank as bank_lib
from efn_jax.memory import growth
from efn_jax.memory.collect import append_episodes, run_episodes
from efn_jax.metrics import gap_outside_intervals, summarize
from efn_jax.running import experiment
from efn_jax.running.trainer import Trainer

SHIFT = 0.3  # |d_s|: twice the success radius, so the base policy mostly misses
TRAIN_SITES = (0, 32)  # (first, count)
HELD_OUT_SITES = (100, 8)
PER_TASK_AND_SITE = 32  # demonstrations per task and site in a bank
EVAL_EPISODES = 512
GROWTH_WAVES = 6  # waves of EVAL_EPISODES episodes at the held-out sites, each growing the bank with its successes
SEED = 0

CONFIG = toy.CONFIG.replace(
    method=dict(experience_context="transition", retrieved_action="executed"),
    retrieval=dict(top_n_rollouts=PER_TASK_AND_SITE),
    train=dict(total_steps=32 * 25 * 24))


def site_shift(site):
    """d_s [..., 2]: SHIFT in a direction fixed per site."""
    angle = jax.vmap(lambda s: jax.random.uniform(jax.random.fold_in(jax.random.key(77), s), (), maxval=2 * np.pi))(
        jnp.atleast_1d(site).reshape(-1)).reshape(jnp.shape(site))
    return SHIFT * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)


class SiteEnv(toy.PointEnv):
    """``toy.PointEnv`` whose episodes run at sites drawn from ``sites`` (first, count): ``info['site']``, and tokens
    of the perceived position p + d_s."""

    def __init__(self, num_envs: int, sites: tuple[int, int]):
        super().__init__(num_envs)
        self.sites = sites

    def _draw_sites(self, keys):
        first, count = self.sites
        return first + jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, 5), (), 0, count))(keys)

    def _at_sites(self, state: State, site) -> State:
        info = dict(state.info, site=site.astype(jnp.int32))
        return state.replace(obs=toy.encode(state.pipeline_state + site_shift(site)), info=info)

    def reset(self, rng) -> State:
        state = super().reset(rng)
        return self._at_sites(state, self._draw_sites(state.info["rng"]))

    def step(self, state: State, control) -> State:
        inner = state.replace(info={k: v for k, v in state.info.items() if k != "site"})
        nxt = super().step(inner, control)
        site = jnp.where(nxt.done > 0, self._draw_sites(nxt.info["rng"]), state.info["site"])
        return self._at_sites(nxt, site)


class SitePolicy(toy.PointPolicy):
    """The frozen base policy steps towards the goal from the perceived position."""

    def latent_action(self, state, rng):
        perceived = state.pipeline_state + site_shift(state.info["site"])
        step = toy.K * (jnp.asarray(toy.GOALS)[state.info["task_id"]] - perceived)
        return jnp.broadcast_to(step / toy.LATENT_GAIN, toy.SHAPES.action_shape)


POLICY = SitePolicy()


def oracle(env_state, base_latent, memory, rng):
    """The base policy with the site's shift removed: the successful experience a site's bank holds."""
    correction = toy.K * site_shift(env_state.info["site"]) / toy.LATENT_GAIN
    return base_latent + correction[:, None, :], memory, None


def build_bank(sites, rng, per_task_and_site: int = PER_TASK_AND_SITE):
    """(bank of the oracle's rollouts at ``sites``, about ``per_task_and_site`` per task and site; their success)."""
    n = per_task_and_site * len(toy.GOALS) * sites[1]

    @jax.jit
    def build(rng):
        episodes = run_episodes(SiteEnv(n, sites), POLICY, oracle, None, n, toy.HORIZON, rng, record=True)
        bank = bank_lib.create(n * toy.HORIZON, toy.SHAPES.token_shape, toy.SHAPES.action_shape,
                               toy.SHAPES.instruction_dim, n, num_tasks=len(toy.GOALS))
        return append_episodes(bank, episodes, POLICY, admit=episodes.success), jnp.mean(episodes.success)

    return build(rng)


def evaluate(config, params, bank, seed):
    """The frozen EFN at the held-out sites with their real bank, the sites relabelled and an empty bank, and the
    base policy, all on the same reset keys."""
    memory = (None, None)  # the base policy's and EFN's carries: neither keeps one

    @jax.jit
    def rollout(params, bank, rng, index):
        control = controllers.switch([controllers.base(), controllers.efn(POLICY, config, params, bank)], index)
        eps = run_episodes(SiteEnv(EVAL_EPISODES, HELD_OUT_SITES), POLICY, control, memory, EVAL_EPISODES,
                           toy.HORIZON, rng, record=False)
        return eps.success, eps.steps, eps.finished

    rng = jax.random.key(seed + 1000)
    banks = dict(real=bank, other_site=dependence.other_site(bank), empty=dependence.emptied(bank))
    results = {name: summarize(*rollout(params, b, rng, jnp.int32(1))) for name, b in banks.items()}
    results["base"] = summarize(*rollout(params, bank, rng, jnp.int32(0)))
    return results


# The sites preset's retrieval and start on the toy (config.sites): the exact task filter, the best row in training
# as at evaluation, a mean head at zero, and the training bank growing with the policy's own successes. Measured
# (2-core CPU, 2026-12-23, real / other_site / base %): seeds 0, 1, 2: 100.0 / 56.2 / 22.3, 100.0 / 60.5 / 28.1,
# 100.0 / 55.7 / 23.4 (CONFIG, the paper's sampled top-n retrieval: 92.6 / 53.5 / 22.3 on seed 0 at this code). The
# "correction" context (a_hat - a0_hat and F_hat - F_t as inputs too) did worse: 85.0 / 36.7 with these settings,
# 30.3 / 25.6 with CONFIG's (seed 0), and is not the preset's.
SITES_PATH = CONFIG.replace(retrieval=dict(task_match="exact", selection="argmax"), network=dict(mean_init_scale=0.0),
                            bank=dict(grow=True, grow_cap=8))


def run(config=CONFIG, seed=SEED) -> dict:
    train_bank, oracle_success = build_bank(TRAIN_SITES, jax.random.key(seed + 2))
    eval_bank, _ = build_bank(HELD_OUT_SITES, jax.random.key(seed + 3))
    if config.bank.grow:  # room for the policy's own successes beside the demonstrations
        train_bank = growth.starting_bank(train_bank, max_vol=config.bank.grow_cap, num_suite_tasks=len(toy.GOALS),
                                          slot_len=toy.HORIZON, num_sites=TRAIN_SITES[1])
    params, metrics = toy.train(config, train_bank, seed, SiteEnv(config.train.num_envs, TRAIN_SITES), POLICY)
    return dict(evaluate(config, params, eval_bank, seed), oracle_success=float(oracle_success), metrics=metrics,
                params=params)


def growth_curve(config, params, seed, start: int = 0, waves: int = GROWTH_WAVES, vol: int | None = None) -> dict:
    """Live growth at frozen weights (Sec. 3.4): the trained EFN runs waves of episodes at the held-out sites,
    starting from ``start`` demonstrations per task and site (0: no experience of those sites, so its first wave is
    the base policy), and after each wave its own successful rollouts (their frames and *executed* actions, at
    their site) enter the bank. Each wave is scored as it runs; ``frozen`` replays the same waves (same reset keys)
    with the starting bank. Returns per-wave summaries and the mean stored rollouts per task and site before each
    wave."""
    memory = None  # EFN's carry: it keeps none
    env = SiteEnv(EVAL_EPISODES, HELD_OUT_SITES)
    grow = live_growth.make_grow(POLICY)
    groups = len(toy.GOALS) * HELD_OUT_SITES[1]
    demos, _ = build_bank(HELD_OUT_SITES, jax.random.key(seed + 3), max(start, 1))
    start_bank = growth.starting_bank(demos, max_vol=-(-waves * EVAL_EPISODES // groups), per_task=start,
                                      num_suite_tasks=len(toy.GOALS), slot_len=toy.HORIZON, num_sites=HELD_OUT_SITES[1])

    @jax.jit
    def wave(params, bank, rng):
        return run_episodes(env, POLICY, controllers.efn(POLICY, config, params, bank), memory, EVAL_EPISODES,
                            toy.HORIZON, rng, record=True)

    start_bank = growth.with_vol(start_bank, vol)
    bank, curve = jax.tree.map(jnp.copy, start_bank), dict(grown=[], frozen=[], stored=[])
    for w in range(waves):
        rng = jax.random.fold_in(jax.random.key(seed + 2000), w)
        curve["stored"].append(float(bank_lib.num_rollouts(bank)) / groups)
        episodes = wave(params, bank, rng)
        curve["grown"].append(summarize(episodes.success, episodes.steps, episodes.finished))
        frozen = wave(params, start_bank, rng)
        curve["frozen"].append(summarize(frozen.success, frozen.steps, frozen.finished))
        bank = grow(bank, episodes)[0]
    return curve


def train_growing(config, seed, grow_from: int = 8):
    """``run``'s training, with the training bank growing: after each epoch from ``grow_from`` on, the current
    policy (frozen, deterministic) runs EVAL_EPISODES episodes at the training sites and its successful rollouts
    enter the bank beside the demonstrations, so that the actor also trains on retrieved experience of its own
    quality. Returns the actor parameters. (Each wave's env steps come on top of the training budget.)"""
    t = config.train
    epochs = t.total_steps // (t.num_envs * t.steps_per_epoch)
    demos, _ = build_bank(TRAIN_SITES, jax.random.key(seed + 2))
    groups = len(toy.GOALS) * TRAIN_SITES[1]
    bank = growth.starting_bank(demos, max_vol=-(-epochs * EVAL_EPISODES // groups), num_suite_tasks=len(toy.GOALS),
                                slot_len=toy.HORIZON, num_sites=TRAIN_SITES[1])
    trainer = Trainer(config, SiteEnv(t.num_envs, TRAIN_SITES), POLICY)
    carry, epoch = jax.jit(trainer.init)(jax.random.key(seed), bank), experiment.jit_epoch(trainer)
    memory, env, grow = None, SiteEnv(EVAL_EPISODES, TRAIN_SITES), live_growth.make_grow(POLICY)

    @jax.jit
    def wave(params, bank, rng):
        return run_episodes(env, POLICY, controllers.efn(POLICY, config, params, bank), memory, EVAL_EPISODES,
                            toy.HORIZON, rng, record=True)

    for e in range(epochs):
        carry, _ = epoch(carry, bank, t.steps_per_epoch)
        if e >= grow_from:
            rng = jax.random.fold_in(jax.random.key(seed + 5000), e)
            bank = grow(bank, wave(carry.train.actor_params, bank, rng))[0]
    return carry.train.actor_params


def _line(r) -> str:
    return ", ".join(f"{k} {r[k]['success']:.1f}% [{r[k]['ci_low']:.1f}, {r[k]['ci_high']:.1f}]"
                     for k in ("real", "other_site", "empty", "base"))


@pytest.fixture(scope="module")
def transition():
    return run()


@pytest.mark.slow  # ~45 s of training on 2 cores
def test_efn_follows_its_sites_experience(transition):
    r = transition
    assert r["oracle_success"] > 0.95
    assert gap_outside_intervals(r["real"], r["base"]), _line(r)
    assert gap_outside_intervals(r["real"], r["other_site"]), _line(r)
    assert gap_outside_intervals(r["real"], r["empty"]), _line(r)


@pytest.mark.slow  # ~90 s of training on 2 cores
def test_the_sites_preset_path_follows_its_sites_experience():
    r = run(SITES_PATH)
    assert gap_outside_intervals(r["real"], r["base"]), _line(r)
    assert gap_outside_intervals(r["real"], r["other_site"]), _line(r)
    assert r["real"]["success"] >= 90.0, _line(r)


@pytest.mark.slow  # ~70 s: the training of ``transition`` and six waves of growth
@pytest.mark.xfail(strict=True, reason="the frozen EFN's own successful rollouts make it worse, not better: from 4 "
                   "demonstrations per task and site, six waves of success-only growth take seed 0 from 58.0% to "
                   "45.1% (bench/results/README.md, 'Growth from its own experience')")
def test_the_frozen_efn_improves_as_its_own_bank_grows(transition):
    curve = growth_curve(CONFIG, transition["params"], SEED, start=4)
    first, last = curve["grown"][0], curve["grown"][-1]
    line = ", ".join(f"{v:.1f} rollouts: {g['success']:.1f}%" for v, g in zip(curve["stored"], curve["grown"]))
    assert gap_outside_intervals(last, first), line
