"""EFN actor / twin critic (App. B.3) and the tanh-squashed Gaussian (Sec. 3.3), on smoke-sized shapes."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax import config as cfglib
from efn_jax.learning import networks as nets
from efn_jax.learning import residual as residual_lib


@pytest.fixture(scope="module")
def params(cfg):
    return nets.init_params(cfg, jax.random.key(0))


@pytest.fixture(scope="module")
def actor_fn(cfg):
    return jax.jit(functools.partial(nets.Actor(cfg).apply, train=False))


@pytest.fixture(scope="module")
def critic_fn(cfg):
    return jax.jit(nets.TwinCritic(cfg).apply)


BATCH = (2, 2)  # two leading dims; every batched test uses this shape so the jitted functions compile once


def _inputs(cfg, batch=BATCH, seed=1):
    k1, k2, k3, k4 = jax.random.split(jax.random.key(seed), 4)
    s = cfg.shapes
    tok = lambda k: jax.random.normal(k, batch + s.token_shape)
    act = lambda k: 0.3 * jax.random.normal(k, batch + s.action_shape)
    return tok(k1), act(k2), tok(k3), act(k4)


def test_actor_shapes_batched_and_unbatched(cfg, params, actor_fn):
    cur, a0, ret, a_ret = _inputs(cfg)
    mean, log_std = actor_fn(params["actor"], cur, a0, ret, a_ret)
    assert mean.shape == log_std.shape == (2, 2) + cfg.shapes.action_shape
    assert mean.dtype == log_std.dtype == jnp.float32
    m1, s1 = actor_fn(params["actor"], cur[1, 0], a0[1, 0], ret[1, 0], a_ret[1, 0])
    assert m1.shape == cfg.shapes.action_shape
    np.testing.assert_allclose(m1, mean[1, 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s1, log_std[1, 0], rtol=1e-5, atol=1e-6)


def test_mean_head_starts_near_zero_and_depends_on_inputs(cfg, params, actor_fn):
    cur, a0, ret, a_ret = _inputs(cfg)
    mean, _ = actor_fn(params["actor"], cur, a0, ret, a_ret)
    assert float(jnp.max(jnp.abs(mean))) < 0.05  # training starts at the base policy
    assert float(jnp.std(mean[0] - mean[1])) > 0.0
    other, _ = actor_fn(params["actor"], cur, a0, ret[::-1], a_ret[::-1])
    assert not np.allclose(other, mean)  # the retrieved experience conditions the output


def test_log_std_stays_within_its_bounds(cfg, params, actor_fn):
    net = cfg.network
    big = jax.tree_util.tree_map_with_path(
        lambda path, x: x * 1e7 if "log_std" in jax.tree_util.keystr(path) and "kernel" in jax.tree_util.keystr(path)
        else x, params["actor"])
    _, log_std = actor_fn(big, *_inputs(cfg))
    assert float(log_std.min()) >= net.log_std_min and float(log_std.max()) <= net.log_std_max
    np.testing.assert_allclose([float(log_std.min()), float(log_std.max())], [net.log_std_min, net.log_std_max],
                               atol=1e-3)  # reached, smoothly (efn_jax.learning.networks.bounded_log_std)


def test_dropout_only_in_train_mode(params, actor_fn):
    cfg = cfglib.smoke().replace(network=dict(dropout=0.5))  # same parameter tree as the smoke preset
    inputs = _inputs(cfg)
    train_fn = jax.jit(lambda k: nets.Actor(cfg).apply(params["actor"], *inputs, train=True, rngs={"dropout": k})[0])
    eval_out = actor_fn(params["actor"], *inputs)[0]  # eval mode: dropout is the identity
    a, b = train_fn(jax.random.key(1)), train_fn(jax.random.key(2))
    assert not np.allclose(a, b) and not np.allclose(a, eval_out)


def test_twin_critics_shapes_and_independence(cfg, params, critic_fn):
    cur, a0, ret, a_ret = _inputs(cfg)
    q = critic_fn(params["critic"], cur, ret, a0, a_ret)
    assert q.shape == (2,) + BATCH and q.dtype == jnp.float32
    assert not np.allclose(q[0], q[1])
    q1 = critic_fn(params["critic"], cur[1, 0], ret[1, 0], a0[1, 0], a_ret[1, 0])
    assert q1.shape == (2,)
    np.testing.assert_allclose(q1, q[:, 1, 0], rtol=1e-5, atol=1e-6)
    leaves = jax.tree.leaves(params["critic"])
    assert all(x.shape[0] == 2 for x in leaves)
    assert any(not np.allclose(x[0], x[1]) for x in leaves)
    q_shift = critic_fn(params["critic"], cur, ret, a0 + 0.5, a_ret)
    assert not np.allclose(q_shift, q)  # the critic sees the corrected action


def test_bfloat16_compute_keeps_float32_params_and_outputs(params):
    cfg = cfglib.smoke().replace(network=dict(dtype="bfloat16"))
    abstract = nets.abstract_params(cfg)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(abstract))
    assert jax.tree.structure(abstract) == jax.tree.structure(params)
    cur, a0, ret, a_ret = _inputs(cfg)

    @jax.jit
    def forward(p):
        mean, log_std = nets.Actor(cfg).apply(p["actor"], cur, a0, ret, a_ret)
        return mean, log_std, nets.TwinCritic(cfg).apply(p["critic"], cur, ret, a0, a_ret)

    mean, log_std, q = forward(params)
    for x in (mean, log_std, q):
        assert x.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(x)))


# ----------------------------------------------------------------------------------- squashed Gaussian

def _reference_log_prob(mean, log_std, residual, scale):
    """float64 NumPy: log N(u; mean, std) - log(1 - tanh(u)^2), u = atanh(residual / scale): the density of the
    unit residual y = residual / scale, whatever the range."""
    mean, log_std, residual = (np.asarray(x, np.float64) for x in (mean, log_std, residual))
    u = np.arctanh(residual / scale)
    std = np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    return np.sum(gauss - np.log1p(-np.tanh(u) ** 2), axis=(-2, -1))


@pytest.mark.parametrize("scale", [0.5, 1.0, 2.5])
def test_log_prob_matches_float64_reference(scale):
    k1, k2, k3 = jax.random.split(jax.random.key(scale.__hash__() % 1000), 3)
    mean = jax.random.uniform(k1, (6, 4, 16), minval=-1.5, maxval=1.5)
    log_std = jax.random.uniform(k2, (6, 4, 16), minval=-2.0, maxval=0.0)
    residual, log_prob = jax.jit(residual_lib.sample)(mean, log_std, k3, scale)
    assert residual.shape == mean.shape and log_prob.shape == (6,)
    assert float(jnp.max(jnp.abs(residual))) <= scale
    ref = _reference_log_prob(mean, log_std, residual, scale)
    np.testing.assert_allclose(log_prob, ref, rtol=2e-4, atol=2e-2)
    again = residual_lib.log_prob(mean, log_std, residual, scale)
    np.testing.assert_allclose(again, ref, rtol=2e-4, atol=2e-2)
    unit_sample = residual_lib.sample(mean, log_std, k3, 1.0)[1]  # the same draw at range 1: the same log pi
    np.testing.assert_allclose(log_prob, unit_sample, rtol=1e-6)


def test_squashed_density_integrates_to_one_over_the_unit_range():
    scale = 0.7
    unit = np.linspace(-1.0, 1.0, 200_001)[1:-1]
    residual = jnp.asarray(scale * unit, jnp.float32).reshape(-1, 1, 1)
    mean, log_std = jnp.full_like(residual, 0.4), jnp.full_like(residual, -0.5)
    density = np.exp(np.asarray(residual_lib.log_prob(mean, log_std, residual, scale), np.float64))
    integral = np.sum(0.5 * (density[1:] + density[:-1]) * np.diff(unit))  # trapezoid rule (numpy 1.x and 2.x)
    assert abs(integral - 1.0) < 1e-3


def test_copy_path_mixes_the_retrieved_correction_by_its_weight():
    """Delta a = w clip(c_hat) + (1 - w) scale tanh(mean) (float64 reference); w = exp(-lam d / d95); the mix
    inverts (``unit_of``) wherever w < 1, so log pi is the unit residual's."""
    rng = np.random.default_rng(3)
    scale, lam, d95 = 0.8, 10.0, 0.2
    mean = rng.normal(size=(5, 4, 16)).astype(np.float32)
    correction = rng.uniform(-1.5, 1.5, size=(5, 4, 16)).astype(np.float32)
    distance = np.array([0.0, 0.01, 0.05, 0.2, 1.0], np.float32)
    w = np.exp(-lam * distance.astype(np.float64) / d95)
    copy = residual_lib.Copy(residual_lib.copy_weight(distance, d95, lam), correction)
    np.testing.assert_allclose(np.asarray(copy.weight), w, rtol=1e-6)
    got = np.asarray(residual_lib.deterministic(jnp.asarray(mean), scale, copy), np.float64)
    ref = w[:, None, None] * np.clip(correction, -scale, scale) + (1 - w[:, None, None]) * scale * np.tanh(mean)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(got) <= scale + 1e-6)
    log_std = np.full_like(mean, -1.0)
    residual, log_prob = residual_lib.sample(jnp.asarray(mean), jnp.asarray(log_std), jax.random.key(1), scale, copy)
    again = residual_lib.log_prob(jnp.asarray(mean), jnp.asarray(log_std), residual, scale, copy)
    np.testing.assert_allclose(np.asarray(again)[1:], np.asarray(log_prob)[1:], rtol=1e-3)  # w(d=0) = 1: no inverse


def test_log_std_bound_keeps_its_gradient_at_and_beyond_the_bounds():
    """``bounded_log_std`` stays inside (low, high), is about the identity inside, and passes a gradient of the
    right sign everywhere (a hard clip passes none beyond a bound); the head's bias starts it at init_log_std."""
    low, high = -20.0, -1.4
    raw = jnp.array([-40.0, -20.0, -5.0, -3.0, -1.4, 0.0, 10.0])
    out = np.asarray(nets.bounded_log_std(raw, low, high))
    assert np.all(out >= low) and np.all(out <= high)
    np.testing.assert_allclose(out[3], -3.0, atol=0.2)
    grads = np.asarray(jax.vmap(jax.grad(lambda x: nets.bounded_log_std(x, low, high)))(raw))
    assert np.all(grads > 0)
    assert grads[-1] > 1e-6 and grads[4] > 0.4  # beyond and at the upper bound
    for target in (np.log(0.05), np.log(0.38), -10.0):
        b = nets.log_std_bias(float(target), low, 2.0)
        assert float(nets.bounded_log_std(jnp.float32(b), low, 2.0)) == pytest.approx(target, abs=1e-5)


def test_residual_range_and_deterministic_mode():
    mean = jnp.array([[-50.0, -1.0, 0.0, 0.3, 80.0]])
    log_std = jnp.full_like(mean, 2.0)
    residual, log_prob = residual_lib.sample(mean, log_std, jax.random.key(0), 0.25)
    assert float(jnp.max(jnp.abs(residual))) <= 0.25 and bool(jnp.isfinite(log_prob))
    det = residual_lib.deterministic(mean, 0.25)
    np.testing.assert_allclose(det, 0.25 * np.tanh(np.asarray(mean)), rtol=1e-6)
    assert float(jnp.max(jnp.abs(det))) <= 0.25


def test_base_action_direct_action_switch(cfg):
    a0 = jnp.ones(cfg.shapes.action_shape)
    np.testing.assert_array_equal(nets.base_action(a0, cfg), a0)
    direct = cfg.replace(method=dict(direct_action=True))
    np.testing.assert_array_equal(nets.base_action(a0, direct), jnp.zeros_like(a0))


# ----------------------------------------------------------------------------------- presets

def test_paper_preset_builds_with_paper_shapes():
    cfg = cfglib.paper()
    shapes = nets.abstract_params(cfg)  # jax.eval_shape: no memory is allocated
    actor, critic = shapes["actor"]["params"], shapes["critic"]["params"]
    assert actor["map_cur"]["seeds"].shape == (4, 1024)
    assert actor["map_cur"]["proj"]["kernel"].shape == (4096, 1024)
    assert actor["cur_action_proj"]["kernel"].shape == (4096, 1024)
    assert actor["mean"]["kernel"].shape == (1024, 4096)
    assert {k for k in actor if k.startswith("encoder_")} == {"encoder_0", "encoder_1"}
    assert critic["critics"]["map_cur"]["seeds"].shape == (2, 1, 1024)
    assert nets.param_count(shapes["actor"]) == 73_492_480
    assert nets.param_bytes(shapes["actor"]) == 4 * 73_492_480
    assert nets.param_bytes(shapes["actor"], jnp.bfloat16) == 2 * 73_492_480
    tokens = jax.ShapeDtypeStruct((256, 4096), jnp.float32)
    action = jax.ShapeDtypeStruct((4, 4096), jnp.float32)
    mean, log_std = jax.eval_shape(nets.Actor(cfg).apply, shapes["actor"], tokens, action, tokens, action)
    assert mean.shape == log_std.shape == (4, 4096)
    q = jax.eval_shape(nets.TwinCritic(cfg).apply, shapes["critic"], tokens, tokens, action, action)
    assert q.shape == (2,)


def test_default_preset_param_count():
    shapes = nets.abstract_params(cfglib.default())
    assert 0 < nets.param_count(shapes["actor"]) < 5_000_000
