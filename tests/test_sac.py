"""SAC pieces (Sec. 3.3, App. B.2) against float64 NumPy computations of the same formulas."""
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from efn_jax import config as config_lib
from efn_jax.learning import residual as residual_lib, reward as reward_lib, sac
from efn_jax.learning.networks import Context, policy_distribution

CFG = config_lib.smoke()
B = 6
# one jitted program per config, shared by the tests (each compile of a gradient step costs seconds on CPU)
init_state = jax.jit(sac.init_training_state, static_argnums=0)
sgd_step = jax.jit(sac.sgd_step, static_argnums=0)


@pytest.fixture
def rng(request):
    return np.random.default_rng(zlib.crc32(request.node.name.encode()))


@pytest.fixture(scope="module")
def state():
    return init_state(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def sample_and_q():
    """(Delta a, log pi, Q [2, B]) through jit: eager Flax applies compile op by op and are slow on CPU."""
    def f(actor_params, critic_params, ctx, key, train):
        res, logp = sac.sample_action(CFG, actor_params, ctx, key, train=train)
        return res, logp, sac.q_values(CFG, critic_params, ctx, res)
    return jax.jit(f, static_argnums=4)


def random_ctx(rng):
    s = CFG.shapes
    f = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(np.float32))
    return Context(f(B, *s.token_shape), f(B, *s.action_shape), f(B, *s.token_shape), f(B, *s.action_shape))


def test_critic_target_matches_soft_bellman_backup(rng, state, sample_and_q):
    next_ctx = random_ctx(rng)
    reward = rng.normal(size=B).astype(np.float32)
    discount = (rng.uniform(size=B) > 0.3).astype(np.float32)
    key = jax.random.key(3)
    target_fn = jax.jit(sac.critic_target, static_argnums=0)
    y = np.asarray(target_fn(CFG, state, next_ctx, reward, discount, key), np.float64)
    _, logp, q = sample_and_q(state.actor_params, state.target_critic_params, next_ctx, key, False)
    q = np.asarray(q, np.float64)
    alpha = np.exp(float(state.log_alpha))
    ref = reward + CFG.sac.gamma * discount * (q.min(0) - alpha * np.asarray(logp, np.float64))
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


def test_critic_loss_is_masked_twin_mse(rng, state):
    ctx = random_ctx(rng)
    residual = jnp.asarray(rng.uniform(-0.5, 0.5, size=(B, *CFG.shapes.action_shape)).astype(np.float32))
    target = rng.normal(size=B).astype(np.float32)
    mask = np.array([1, 0, 1, 1, 0, 1], np.float32)
    loss, mean_q = sac.critic_loss(state.critic_params, CFG, ctx, residual, target, mask)
    q = np.asarray(sac.q_values(CFG, state.critic_params, ctx, residual), np.float64)
    ref = (mask * ((q - target) ** 2).sum(0)).sum() / mask.sum()
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5)
    np.testing.assert_allclose(float(mean_q), q.mean(), rtol=1e-5, atol=1e-6)


def test_actor_loss_is_alpha_logp_minus_min_q(rng, state, sample_and_q):
    ctx = random_ctx(rng)
    key = jax.random.key(5)
    loss_fn = jax.jit(sac.actor_loss, static_argnums=1)
    loss, (logp, distill) = loss_fn(state.actor_params, CFG, state.critic_params, state.log_alpha, ctx, key)
    assert float(distill) == 0.0  # no teacher
    _, logp_ref, q = sample_and_q(state.actor_params, state.critic_params, ctx, key, True)
    q = np.asarray(q, np.float64)
    alpha = np.exp(float(state.log_alpha))
    ref = np.mean(alpha * np.asarray(logp_ref, np.float64) - q.min(0))
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(logp), np.asarray(logp_ref), rtol=1e-6)


@pytest.mark.slow  # its two reference forwards compile on their own (~13 s); test_sgd_step_updates_every_part runs it
def test_shared_policy_forward_gives_both_distributions_and_the_actor_gradient(rng, state):
    """sgd_step's one actor forward over [ctx; next_ctx] (dropout 0) against two separate forwards and the
    gradient of actor_loss itself."""
    ctx, next_ctx = random_ctx(rng), random_ctx(rng)
    key = jax.random.key(7)
    critic, log_alpha = state.critic_params, state.log_alpha

    @jax.jit
    def shared(params):
        dist, next_dist, pullback = sac.shared_policy_forward(CFG, params, ctx, next_ctx)
        g = jax.grad(lambda d: sac.actor_loss_of_distribution(d, CFG, critic, log_alpha, ctx, key)[0])(dist)
        return dist, next_dist, pullback(g)

    @jax.jit
    def separate(params):
        dists = [policy_distribution(CFG, params, c) for c in (ctx, next_ctx)]
        return dists, jax.grad(lambda p: sac.actor_loss(p, CFG, critic, log_alpha, ctx, key)[0])(params)

    dist, next_dist, grads = shared(state.actor_params)
    (want, want_next), want_grads = separate(state.actor_params)
    for got, ref in zip(jax.tree.leaves((dist, next_dist)), jax.tree.leaves((want, want_next))):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-5, atol=1e-6)
    assert CFG.network.dropout == 0  # the case sgd_step shares the forward in
    scale = max(float(np.max(np.abs(w))) for w in jax.tree.leaves(want_grads))
    assert scale > 0
    for got, ref in zip(jax.tree.leaves(grads), jax.tree.leaves(want_grads)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-5 * scale)


@pytest.mark.parametrize("entropy_above_target", [True, False])
def test_alpha_moves_toward_target_entropy(entropy_above_target):
    h_target = sac.target_entropy(CFG)
    log_prob = jnp.full(8, -h_target + (-1.0 if entropy_above_target else 1.0))  # entropy = -log_prob
    log_alpha = jnp.asarray(0.0)
    opt = optax.adam(CFG.sac.alpha_lr)
    grad = jax.grad(sac.alpha_loss)(log_alpha, log_prob, h_target)
    update, _ = opt.update(grad, opt.init(log_alpha), log_alpha)
    new = float(optax.apply_updates(log_alpha, update))
    # too much entropy -> lower the temperature; too little -> raise it
    assert (new < 0.0) if entropy_above_target else (new > 0.0)


def test_critic_target_without_entropy_and_with_a0_where_nothing_is_retrieved(rng, state, sample_and_q):
    """``sac.backup_entropy=False``: y = r + gamma d min Q'(c', a0' + Delta a'), no -alpha log pi; and where
    ``next_valid`` is 0 the next action is a0' itself, as the deployed policy's there."""
    cfg = CFG.replace(sac=dict(backup_entropy=False))
    next_ctx = random_ctx(rng)
    reward = rng.normal(size=B).astype(np.float32)
    discount = np.ones(B, np.float32)
    next_valid = np.array([1, 0, 1, 0, 1, 1], np.float32)
    key = jax.random.key(11)
    target_fn = jax.jit(sac.critic_target, static_argnums=0)
    y = np.asarray(target_fn(cfg, state, next_ctx, reward, discount, key, None, next_valid), np.float64)
    res, _, q_sampled = sample_and_q(state.actor_params, state.target_critic_params, next_ctx, key, False)
    q_a0 = np.asarray(sac.q_values(CFG, state.target_critic_params, next_ctx, jnp.zeros_like(res)), np.float64)
    q = np.where(next_valid[None] > 0, np.asarray(q_sampled, np.float64), q_a0)
    np.testing.assert_allclose(y, reward + CFG.sac.gamma * q.min(0), rtol=1e-5, atol=1e-5)


def test_actor_loss_masks_samples_without_a_row_and_adds_the_teacher(rng, state, sample_and_q):
    """The actor's loss over the samples where a row was retrieved (``weight``), plus teacher_weight times the
    mean squared distance of the squashed mean from the clipped teacher correction in units of the range (float64
    reference)."""
    cfg = CFG.replace(sac=dict(teacher_weight=2.0))
    ctx = random_ctx(rng)
    key = jax.random.key(13)
    weight = np.array([1, 1, 0, 1, 0, 1], np.float32)
    scale = residual_lib.scale(CFG)
    teacher = rng.uniform(-2 * scale, 2 * scale, size=(B, *CFG.shapes.action_shape)).astype(np.float32)
    loss_fn = jax.jit(sac.actor_loss, static_argnums=1)
    loss, (logp, distill) = loss_fn(state.actor_params, cfg, state.critic_params, state.log_alpha, ctx, key,
                                    weight, teacher)
    _, logp_ref, q = sample_and_q(state.actor_params, state.critic_params, ctx, key, True)
    mean, _ = policy_distribution(CFG, state.actor_params, ctx, key, train=True)
    own = scale * np.tanh(np.asarray(mean, np.float64))
    per_sample = np.mean(((own - np.clip(teacher, -scale, scale)) / scale) ** 2, axis=(-2, -1))
    sac_term = np.float64(np.exp(float(state.log_alpha))) * np.asarray(logp_ref, np.float64) \
        - np.asarray(q, np.float64).min(0)
    ref_distill = (weight * per_sample).sum() / weight.sum()
    np.testing.assert_allclose(float(distill), ref_distill, rtol=1e-5)
    np.testing.assert_allclose(float(loss), (weight * sac_term).sum() / weight.sum() + 2.0 * ref_distill,
                               rtol=1e-5, atol=1e-5)


def test_target_entropy_does_not_depend_on_the_residual_range():
    """log pi lives in the squashed unit range, so the entropy target is the same whatever the residual's scale:
    the target_std form is the entropy of that Gaussian per dimension."""
    dim = CFG.shapes.action_tokens * CFG.shapes.action_dim
    for scale in (0.1, 1.0, 4.0):
        cfg = CFG.replace(network=dict(residual_scale=scale), sac=dict(target_std=0.05))
        assert sac.target_entropy(cfg) == pytest.approx(dim * (np.log(0.05) + 0.5 * np.log(2 * np.pi * np.e)))


def test_a_success_bonus_under_the_env_reward_is_refused():
    with pytest.raises(ValueError, match="success_bonus.*dense reward only"):
        CFG.replace(method=dict(reward_source="env", success_bonus=5.0))
    assert config_lib.with_learner(config_lib.fast(), "resact").method.success_bonus == 0  # switched off with it
    assert config_lib.ablate(config_lib.fast(), "no_dense").method.success_bonus == 0


def test_target_entropy_is_minus_kappa_times_dim():
    s = CFG.shapes
    assert sac.target_entropy(CFG) == pytest.approx(-0.25 * s.action_tokens * s.action_dim)
    paper = config_lib.paper()
    assert sac.target_entropy(paper) == pytest.approx(-0.25 * 4 * 4096)


def test_polyak_update(rng):
    target = {"a": rng.normal(size=(3, 4)), "b": rng.normal(size=5)}
    online = {"a": rng.normal(size=(3, 4)), "b": rng.normal(size=5)}
    out = sac.polyak(target, online, 0.005)
    for k in target:
        np.testing.assert_allclose(np.asarray(out[k]), 0.995 * target[k] + 0.005 * online[k], rtol=1e-6)


def test_reward_normaliser_tracks_mean_and_variance(rng):
    norm = reward_lib.initial_norm()
    data = rng.normal(0.7, 0.02, size=(4000, 64)).astype(np.float32)
    update = jax.jit(lambda norm, batch: reward_lib.update_norm_moments(norm, jnp.mean(batch), jnp.var(batch), 0.01))
    for batch in data:
        norm = update(norm, batch)
    assert abs(float(norm.mean) - 0.7) < 0.005
    assert abs(np.sqrt(float(norm.var)) - 0.02) < 0.004
    z = np.asarray(reward_lib.normalize(norm, jnp.asarray([0.7, 0.72, 10.0]), 4.0))
    assert abs(z[0]) < 0.3 and 0.6 < z[1] < 1.4 and z[2] == 4.0
    # float64 reference on the float32 inputs (near the mean, r - mean loses the digits 0.7 has in float64)
    rewards = np.array([0.7, 0.705, -10.0], np.float32)
    z8 = np.asarray(reward_lib.normalize(norm, jnp.asarray(rewards), 4.0, gain=8.0))
    std = np.sqrt(np.float64(norm.var) + 1e-8)
    expected = 8.0 * (rewards[:2].astype(np.float64) - np.float64(norm.mean)) / std
    np.testing.assert_allclose(z8[:2], expected, rtol=1e-5)
    assert z8[2] == -4.0


@pytest.mark.parametrize("source,bonus", [("dense", 0.0), ("dense", 5.0), ("env", 0.0)])
def test_episode_ends_set_reward_discount_and_mask(source, bonus):
    # steps: running, truncated (time limit), success, running with an invalid retrieved row
    keep = jnp.array([True, False, False, False])
    success = jnp.array([False, False, True, False])
    reward = jnp.array([0.3, -0.2, 0.7, 0.1])
    cfg = CFG.replace(method=dict(reward_source=source, success_bonus=bonus))
    r, discount, mask = (np.asarray(x) for x in sac.episode_ends(cfg, reward, keep, success))
    if source == "dense" and bonus == 0:  # the paper's: every episode end is cut out, nothing is terminal
        np.testing.assert_array_equal(mask, [1, 0, 0, 0])
        np.testing.assert_array_equal(discount, [1, 1, 1, 1])
        np.testing.assert_allclose(r, reward)
    else:  # a success is a kept true terminal; truncations stay cut out
        np.testing.assert_array_equal(mask, [1, 0, 1, 0])
        np.testing.assert_array_equal(discount, [1, 1, 0, 1])
        np.testing.assert_allclose(r, [0.3, -0.2, bonus if source == "dense" else 0.7, 0.1])


def random_batch(rng):
    """(ctx, next_ctx, a batch of transitions between them)."""
    ctx, next_ctx = random_ctx(rng), random_ctx(rng)
    batch = sac.Transition(
        tokens=ctx.tokens, next_tokens=next_ctx.tokens, base_action=ctx.base_action,
        next_base_action=next_ctx.base_action,
        residual=jnp.asarray(rng.uniform(-0.4, 0.4, size=(B, *CFG.shapes.action_shape)).astype(np.float32)),
        prev_tokens=ctx.tokens, prev_action=ctx.base_action, row=jnp.zeros(B), next_row=jnp.zeros(B),
        reward=jnp.asarray(rng.normal(size=B).astype(np.float32)), discount=jnp.ones(B), mask=jnp.ones(B),
        success=jnp.zeros(B), task_id=jnp.zeros(B), valid=jnp.ones(B), next_valid=jnp.ones(B))
    return ctx, next_ctx, batch


def test_sgd_step_updates_every_part(rng, state):
    ctx, next_ctx, batch = random_batch(rng)
    new, metrics = sgd_step(CFG, state, ctx, next_ctx, batch)
    changed = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert changed(new.actor_params, state.actor_params)
    assert changed(new.critic_params, state.critic_params)
    assert float(new.log_alpha) != float(state.log_alpha)
    np.testing.assert_allclose(
        np.asarray(jax.tree.leaves(new.target_critic_params)[0]),
        0.995 * np.asarray(jax.tree.leaves(state.target_critic_params)[0])
        + 0.005 * np.asarray(jax.tree.leaves(new.critic_params)[0]), rtol=1e-5, atol=1e-7)
    assert int(new.grad_steps) == 1
    assert all(np.isfinite(float(v)) for v in metrics.values())


@pytest.mark.slow  # an opt-in layout; its gradient step compiles on its own (~10 s)
def test_flat_optimizer_takes_the_same_adam_steps(rng, state):
    """sac.flat_optimizer runs Adam over one concatenated vector per network: on the same gradients it must take
    the same steps as per-leaf Adam (elementwise either way), and sgd_step must run with its state layout."""
    flat_cfg = CFG.replace(sac=dict(flat_optimizer=True))
    for p, per_leaf, flat in zip((state.actor_params, state.critic_params), sac.optimizers(CFG),
                                 sac.optimizers(flat_cfg)):
        states = per_leaf.init(p), flat.init(p)
        assert len(jax.tree.leaves(states[1])) < len(jax.tree.leaves(states[0]))
        updates = jax.jit(per_leaf.update), jax.jit(flat.update)
        for _ in range(3):
            grads = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape).astype(np.float32)), p)
            (u0, s0), (u1, s1) = updates[0](grads, states[0], p), updates[1](grads, states[1], p)
            for a, b in zip(jax.tree.leaves(u0), jax.tree.leaves(u1)):
                np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6, atol=1e-12)
            states = s0, s1
    ctx, next_ctx, batch = random_batch(rng)
    actor_opt, critic_opt, _ = sac.optimizers(flat_cfg)
    flat_state = state.replace(actor_opt_state=actor_opt.init(state.actor_params),
                               critic_opt_state=critic_opt.init(state.critic_params))
    (_, m0) = sgd_step(CFG, state, ctx, next_ctx, batch)
    new, m1 = sgd_step(flat_cfg, flat_state, ctx, next_ctx, batch)
    for name in ("critic_loss", "actor_loss", "alpha_loss", "mean_q"):  # computed before the updates
        np.testing.assert_allclose(float(m1[name]), float(m0[name]), rtol=1e-5, atol=1e-7, err_msg=name)
    assert jax.tree.structure(new.actor_opt_state) == jax.tree.structure(flat_state.actor_opt_state)


def test_fast_preset_is_default_with_the_learning_check_overrides():
    """bench/results/learning ran the default preset with these --set flags; ``--preset fast`` must be the same
    config with its critic-only start (``sac.actor_warmup``) and its critic (LayerNorm, the task's value as the
    target: bench/results/README.md, "The learned (BC) base on the CPU"), and ``default`` must keep App. B.2's SAC
    values and the paper's reward alone."""
    flags = ["sac.updates_per_step=32", "sac.batch_size=512", "method.success_bonus=5", "sac.tau=0.02",
             "sac.actor_lr=1e-3", "sac.critic_lr=1e-3", "sac.init_alpha=0.01",
             f"sac.actor_warmup={config_lib.FAST_ACTOR_WARMUP}", "network.critic_layer_norm=true",
             "sac.backup_entropy=false"]
    assert config_lib.override(config_lib.default(), flags).replace(name="fast") == config_lib.get_preset("fast")
    s = config_lib.default().sac
    assert (s.tau, s.gamma, s.actor_lr, s.critic_lr, s.alpha_lr) == (0.005, 0.98, 3e-4, 3e-4, 3e-4)
    assert config_lib.default().method.success_bonus == 0
