"""Sizes before work (efn_jax.running.footprint): the training state, by shape inference on the real MJX spec (nothing is
allocated), and the one-line refusals of a replay buffer, envs or an evaluation that cannot fit, with a size that
does."""
import re
import time

import pytest

import envs
from efn_jax import config as config_lib
from efn_jax.errors import UsageError
from efn_jax.running import footprint

CFG = config_lib.smoke()


@pytest.fixture(scope="module")
def spec():
    return envs.spec("spatial")


def test_a_replay_entry_is_the_transition_the_trainer_stores(spec):
    s = CFG.shapes
    frames, actions = s.num_tokens * s.token_dim, s.action_tokens * s.action_dim
    scalars = 9  # row, next_row, reward, discount, mask, success, task_id, valid, next_valid
    efn = footprint.training_bytes(CFG, spec)
    assert efn["per_transition"] == 4 * (2 * frames + 4 * actions + scalars)
    assert efn["replay"] == CFG.sac.replay_capacity * efn["per_transition"] + 2 * 4  # and its two counters
    resact = footprint.training_bytes(config_lib.with_learner(CFG, "resact"), spec)  # F_{t-1} stored too
    assert resact["per_transition"] == efn["per_transition"] + 4 * frames
    r2a = footprint.training_bytes(config_lib.with_learner(CFG, "r2a"), spec)  # and the site
    assert r2a["per_transition"] == efn["per_transition"] + 4
    taught = footprint.training_bytes(CFG.replace(sac=dict(teacher_weight=1.0)), spec)  # the teacher's correction
    assert taught["per_transition"] == efn["per_transition"] + 4 * actions


def test_the_issue_case_is_refused_in_seconds_with_sizes_that_fit(spec):
    """train.py --num_envs 10000000 --set sac.replay_capacity=20000000 used to fail to allocate its state after
    minutes of work."""
    cfg = CFG.replace(train=dict(num_envs=10_000_000), sac=dict(replay_capacity=20_000_000))
    available = 23 * 10**9
    t0 = time.time()
    with pytest.raises(UsageError) as info:
        footprint.check_training_fits(cfg, spec, available=available)
    message = str(info.value)
    assert time.time() - t0 < 10 and "\n" not in message
    assert "20,000,000 transitions x 9,252 bytes = 185.0 GB" in message and "23.0 GB of memory" in message
    fit = re.search(r"--num_envs (\d+) and --set sac.replay_capacity=(\d+)$", message)
    smaller = CFG.replace(train=dict(num_envs=int(fit.group(1))), sac=dict(replay_capacity=int(fit.group(2))))
    footprint.check_training_fits(smaller, spec, available=available)
    big_replay = CFG.replace(sac=dict(replay_capacity=20_000_000))
    with pytest.raises(UsageError, match=r"replay_capacity=(\d+)") as info:
        footprint.check_training_fits(big_replay, spec, available=available)
    capacity = int(re.search(r"replay_capacity=(\d+)", str(info.value)).group(1))
    footprint.check_training_fits(CFG.replace(sac=dict(replay_capacity=capacity)), spec, available=available)


def test_an_evaluation_that_cannot_fit_is_refused(spec):
    need = footprint.eval_bytes(CFG, spec, wave_envs=512, max_vol=1000, offline_rollouts=64)
    assert need["rollouts"] == 64 + 1000 * len(spec.task_ids)
    assert need["waves"] == 2 * 512 * spec.horizon * footprint.step_bytes(CFG)
    footprint.check_eval_fits(CFG, spec, wave_envs=512, max_vol=1000, offline_rollouts=64, available=need["total"])
    with pytest.raises(UsageError, match=r"evaluation of 'spatial' does not fit: .*Vol=1000 .*smaller --vol"):
        footprint.check_eval_fits(CFG, spec, wave_envs=512, max_vol=1000, offline_rollouts=64,
                               available=need["total"] - 1)
