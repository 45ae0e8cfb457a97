"""Experience that carries a site's correction: exact-task retrieval, the training bank's growth with the policy's own
successes, and the site demonstrations (efn_jax.memory.demos, envs' DEMONSTRATOR).

* The exact task filter keeps a query to its own task's rollouts at its site, however few they are: with the
  paper's top-n filter counted among one site's rollouts, a site holding fewer rollouts than n lets every task in.
* The training record (``growth.EpisodeRecord``) appends only episodes that ended in success, whole and as they
  were played (frames, a0, executed action, task, site); a running episode is never in the bank, so no episode
  retrieves from itself (the toy site env of tests/test_learning_sites.py, small and fast to compile).
* (slow) The demonstrator succeeds at the held-out sites (>= 95%), and ``demos.bank`` stores exactly the asked
  number of demonstrations per task and site, with the base policy's a0 beside the demonstrator's executed action.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import test_learning as toy
import test_learning_sites as site_toy
from efn_jax.memory import bank as B
from efn_jax.memory import growth
from efn_jax.retrieval.retrieval import RetrievalConfig, candidate_rollouts, retrieve
from efn_jax.running import experiment
from efn_jax.running.trainer import Trainer

L, C, TA, DA, DL = 2, 8, 2, 3, 4
TASKS, SITES, PER = 3, 2, 2  # two rollouts per task and site: 6 at a site, far fewer than top_n_rollouts


@pytest.fixture(scope="module")
def small_bank():
    """TASKS x SITES x PER rollouts of 4 random steps, task t's instruction the one-hot e_t."""
    bank = B.create(TASKS * SITES * PER * 4, (L, C), (TA, DA), DL, TASKS * SITES * PER, num_tasks=TASKS)
    key = jax.random.key(0)
    for i in range(TASKS * SITES * PER):
        task, site = i % TASKS, (i // TASKS) % SITES
        k1, k2, key = jax.random.split(key, 3)
        bank = B.append_rollout(bank, jax.random.normal(k1, (4, L, C)), jax.random.normal(k2, (4, TA, DA)),
                                jax.nn.one_hot(task, DL), True, task, site=site)
    return bank


def test_exact_task_filter_keeps_the_task_at_a_site_with_fewer_rollouts_than_top_n(small_bank):
    top_n, exact = RetrievalConfig(top_n_rollouts=32), RetrievalConfig(top_n_rollouts=32, task_match="exact")
    tasks, sites = np.asarray(small_bank.rollout_task), np.asarray(small_bank.rollout_site)
    for task in range(TASKS):
        for site in range(SITES):
            l = jax.nn.one_hot(task, DL)
            loose = np.asarray(candidate_rollouts(small_bank, l, top_n, jnp.int32(site)))
            kept = np.asarray(candidate_rollouts(small_bank, l, exact, jnp.int32(site)))
            np.testing.assert_array_equal(loose, sites == site)  # every task of the site passes the top-n filter
            np.testing.assert_array_equal(kept, (sites == site) & (tasks == task))
            keys = jax.random.normal(jax.random.key(task * 7 + site), (16, C))
            found = retrieve(small_bank, keys, jnp.broadcast_to(l, (16, DL)), jax.random.key(1), exact,
                             deterministic=True, site=jnp.int32(site))
            slots = np.asarray(found.topk_rows) // small_bank.slot_len
            live = np.isfinite(np.asarray(found.topk_scores))
            assert live.any(axis=1).all()
            assert (tasks[slots][live] == task).all() and (sites[slots][live] == site).all()


# ------------------------------------------------------------------------------------ growth in training
GROW = site_toy.CONFIG.replace(retrieval=dict(task_match="exact", selection="argmax"),
                               bank=dict(grow=True, grow_cap=2), train=dict(num_envs=16, steps_per_epoch=12))


@pytest.fixture(scope="module")
def grown():
    """Two epochs of the toy site training with the bank growing between them: (bank before, bank after,
    carry after, first own uid)."""
    demos, _ = site_toy.build_bank(site_toy.TRAIN_SITES, jax.random.key(2), per_task_and_site=1)
    t = GROW.train
    start = growth.starting_bank(demos, max_vol=GROW.bank.grow_cap, num_suite_tasks=len(toy.GOALS),
                                 slot_len=toy.HORIZON, num_sites=site_toy.TRAIN_SITES[1])
    trainer = Trainer(GROW, site_toy.SiteEnv(t.num_envs, site_toy.TRAIN_SITES), site_toy.POLICY,
                      horizon=toy.HORIZON)
    first = int(start.num_inserted)
    carry = jax.jit(trainer.init)(jax.random.key(0), start)
    epoch, grow = experiment.jit_epoch(trainer), jax.jit(lambda b, c: trainer.grow_bank(b, c, first))
    bank = start
    for _ in range(2):
        carry, _ = epoch(carry, bank, t.steps_per_epoch)
        pending = carry.env.record
        bank, carry, _ = grow(bank, carry)
    return start, bank, carry, pending, first


def test_growth_appends_whole_successful_episodes_and_never_the_running_one(grown):
    start, bank, carry, pending, first = grown
    own = np.flatnonzero(np.asarray(bank.rollout_valid) & (np.asarray(bank.rollout_uid) >= first))
    assert len(own) > 0, "no successful episode joined the bank"
    assert bool(np.all(np.asarray(bank.rollout_success)[own]))
    counts = {}
    for slot in own:
        group = (int(bank.rollout_task[slot]), int(bank.rollout_site[slot]))
        counts[group] = counts.get(group, 0) + 1
        assert site_toy.TRAIN_SITES[0] <= group[1] < sum(site_toy.TRAIN_SITES)
    assert max(counts.values()) <= GROW.bank.grow_cap
    # the last epoch's pending episodes are in the bank as recorded: frames, a0 and executed actions
    rec = pending
    slot_rows = lambda s: slice(s * bank.slot_len, s * bank.slot_len + int(bank.rollout_length[s]))
    stored = {np.asarray(bank.tokens[slot_rows(s)])[0].tobytes(): s for s in own}
    matched = 0
    for e in np.flatnonzero(np.asarray(rec.pending)):
        n = int(rec.pending_length[e])
        done = 1 - int(rec.slot[e])
        tokens = np.asarray(rec.tokens[e, done, :n])
        s = stored.get(tokens[0].tobytes())
        if s is None:  # the task and site already held grow_cap of the policy's own
            continue
        matched += 1
        assert int(bank.rollout_length[s]) == n and int(bank.rollout_task[s]) == int(rec.pending_task[e])
        np.testing.assert_array_equal(np.asarray(bank.tokens[slot_rows(s)]), tokens)
        np.testing.assert_array_equal(np.asarray(bank.executed[slot_rows(s)]), np.asarray(rec.executed[e, done, :n]))
        np.testing.assert_array_equal(np.asarray(bank.actions[slot_rows(s)]), np.asarray(rec.base[e, done, :n]))
    assert matched > 0
    # the running episodes: their first frames are in no stored row, so retrieval cannot return them
    running = carry.env.record
    rows = np.asarray(bank.tokens)[np.asarray(bank.valid)].reshape(-1, L_TOY * C_TOY)
    for e in range(GROW.train.num_envs):
        if int(running.length[e]) > 0:
            frame = np.asarray(running.tokens[e, int(running.slot[e]), 0]).reshape(-1)
            assert not np.any(np.all(rows == frame, axis=1)), f"env {e}'s running episode is in the bank"


L_TOY, C_TOY = toy.SHAPES.token_shape


# ------------------------------------------------------------------------------------ site demonstrations (MJX)
@pytest.mark.slow  # an MJX rollout compile and two waves of the demonstrator (~90 s on 2 cores)
def test_the_demonstrator_succeeds_at_held_out_sites_and_fills_every_group():
    import envs
    from efn_jax.memory import demos
    from efn_jax.memory.collect import run_episodes

    spec = envs.spec("object", sites=(envs.HELD_OUT_SITES[0], 4))
    n = 128
    env = spec.make_env(n)
    control = demos._controller(spec.demonstrator, n)
    eps = jax.jit(lambda r: run_episodes(env, spec.policy, control, None, n, spec.horizon, r, record=False))(
        jax.random.key(1000))
    assert float(jnp.mean(eps.success)) >= 0.95
    need = demos.per_site(spec, 2)
    bank = demos.bank(spec, need, seed=1000, wave_envs=n)
    assert demos.counts(bank) == need
    valid = np.asarray(bank.valid)
    correction = np.abs(np.asarray(bank.executed)[valid] - np.asarray(bank.actions)[valid]).max(axis=(1, 2))
    assert np.mean(correction > 1e-3) > 0.5  # the executed actions differ from a0: they carry the correction
