"""The site learner's training signals on ``test_learning``'s point-mass toy: the teacher (``sac.teacher_weight``;
the toy's oracle, the base action with its offset removed) is called in training at the actor's own states, the
exported policy holds nothing of it, and neither ``efn_jax.act`` nor the frozen evaluation ever calls it; the
progressive residual (``sac.progressive_steps``); the settings a run does not read, reported."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import test_learning as toy
from efn_jax import config as config_lib
from efn_jax.learning import controllers
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import make_act_fn
from efn_jax.learning.networks import init_params
from efn_jax.memory.collect import run_episodes
from efn_jax.running import checkpoint, experiment
from efn_jax.running.trainer import Trainer

CONFIG = toy.CONFIG.replace(sac=dict(teacher_weight=1.0, batch_size=32, updates_per_step=1),
                            train=dict(num_envs=8, steps_per_epoch=5, total_steps=8 * 5 * 2))


class CountingTeacher:
    """The toy's oracle latent action, counting how often a program that calls it is traced."""

    def __init__(self):
        self.traced = 0

    def __call__(self, env_state, rng):
        self.traced += 1
        return toy.POLICY.latent_action(env_state, rng) - toy.OFFSET / toy.LATENT_GAIN


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    teacher = CountingTeacher()
    bank, _ = toy.build_bank(jax.random.key(2))
    trainer = Trainer(CONFIG, toy.PointEnv(8), toy.POLICY, horizon=toy.HORIZON, teacher=teacher)
    carry = jax.jit(trainer.init)(jax.random.key(0), bank)
    carry, metrics = experiment.jit_epoch(trainer)(carry, bank, CONFIG.train.steps_per_epoch)
    path = os.path.join(str(tmp_path_factory.mktemp("teacher")), "policy")
    checkpoint.export_policy(path, jax.device_get(carry.train.actor_params), CONFIG, bank)
    return teacher, carry, metrics, bank, path


def test_training_distils_the_teacher_at_the_actors_states(trained):
    teacher, carry, metrics, _, _ = trained
    assert teacher.traced > 0
    assert float(metrics["teacher_loss"]) > 0  # the distillation term is computed on the replayed teacher targets


def test_the_exported_policy_and_act_never_call_the_teacher(trained):
    teacher, carry, _, bank, path = trained
    traced = teacher.traced
    loaded = checkpoint.load_policy(path)
    plain = init_params(CONFIG.replace(sac=dict(teacher_weight=0.0)), jax.random.key(0))["actor"]
    assert jax.tree.structure(loaded.params) == jax.tree.structure(plain)  # nothing of the teacher is stored
    assert [x.shape for x in jax.tree.leaves(loaded.params)] == [x.shape for x in jax.tree.leaves(plain)]
    state = toy.PointEnv(4).reset(jax.random.key(5))
    base = jax.vmap(toy.POLICY.latent_action)(state, jax.random.split(jax.random.key(6), 4))
    instruction = jax.vmap(toy.POLICY.instruction)(state.info["task_id"])
    corrected, info = make_act_fn(loaded)(state.obs, base, instruction, jax.random.key(7))
    assert corrected.shape == base.shape and bool(jnp.all(jnp.isfinite(corrected)))
    control = controllers.efn(toy.POLICY, loaded.config, loaded.params, loaded.bank)
    episodes = jax.jit(lambda r: run_episodes(toy.PointEnv(4), toy.POLICY, control, None, 4, toy.HORIZON, r))(
        jax.random.key(8))
    assert np.asarray(episodes.finished).shape == (4,)
    assert teacher.traced == traced  # neither act nor the frozen rollout traced the teacher


def test_a_teacher_weight_without_a_teacher_is_refused():
    with pytest.raises(ValueError, match="teacher_weight.*has none"):
        Trainer(CONFIG, toy.PointEnv(8), toy.POLICY, horizon=toy.HORIZON)


@pytest.mark.parametrize("env_steps,share", [(0, 0.0), (500, 0.5), (2000, 1.0)])
def test_progressive_residual_is_applied_with_a_rising_probability(env_steps, share):
    """``sac.progressive_steps``: each env's decision executes the residual with probability min(1, env steps /
    progressive_steps), and never where no row was retrieved."""
    cfg = CONFIG.replace(sac=dict(teacher_weight=0.0, progressive_steps=1000))
    bank, _ = toy.build_bank(jax.random.key(2))
    trainer = Trainer(cfg.replace(train=dict(num_envs=4096)), toy.PointEnv(4096), toy.POLICY, horizon=toy.HORIZON)
    carry = jax.jit(trainer.init)(jax.random.key(0), bank)
    ts = carry.train.replace(env_steps=jnp.int32(env_steps))
    applied = np.asarray(jax.jit(trainer._applied)(ts, carry.env, jax.random.key(3)))
    valid = np.asarray(carry.env.retrieved.valid)
    assert not applied[~valid].any()
    assert applied[valid].mean() == pytest.approx(share, abs=0.03)


def test_settings_a_run_does_not_read_are_reported():
    notes = experiment.inapplicable_settings(config_lib.sites())
    assert any("reward_norm" in n for n in notes) and any("entropy_kappa" in n for n in notes)
    assert experiment.inapplicable_settings(config_lib.paper()) == []


def test_the_executed_residual_is_clipped_to_a_range_that_widens():
    """``sac.range_start`` / ``sac.range_steps``: the executed (and stored) residual stays within start x the range
    at the first step, the bound widening linearly to the whole range; an actor pushed to the range's edge
    reaches the bound exactly."""
    cfg = CONFIG.replace(sac=dict(teacher_weight=0.0, range_start=0.25, range_steps=1000))
    scale = residual_lib.scale(cfg)
    bank, _ = toy.build_bank(jax.random.key(2))
    trainer = Trainer(cfg.replace(train=dict(num_envs=64)), toy.PointEnv(64), toy.POLICY, horizon=toy.HORIZON)
    carry = jax.jit(trainer.init)(jax.random.key(0), bank)
    bound = jax.jit(trainer._range_bound)
    for env_steps, share in ((0, 0.25), (500, 0.625), (1000, 1.0), (4000, 1.0)):
        ts = carry.train.replace(env_steps=jnp.int32(env_steps))
        assert float(bound(ts)) == pytest.approx(share * scale, rel=1e-6)
    pushed = jax.tree.map(lambda x: x + 3.0, carry.train.actor_params)  # the squashed mean at the range's edge
    ts = carry.train.replace(actor_params=pushed, env_steps=jnp.int32(0))
    _, _, transition, _ = jax.jit(trainer._actor_step)(bank, ts, carry.env)
    executed = np.abs(np.asarray(transition.residual))
    assert executed.max() == pytest.approx(0.25 * scale, rel=1e-5)
