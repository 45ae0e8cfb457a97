"""Tests of the deployment sites (envs/sites.py): a per-site camera shift of objects and regions that the tokens and
the base policy's perception see through, the gripper exact (CPU, real MJX, no mocks).

Compile budget: no default test compiles the MJX step (~30 s here). The resets (`envs.make_batched`, one key) are
jitted once per env in module-scoped fixtures; the step's carrying of the site is checked on its traced shapes
(`jax.eval_shape`), the auto-reset through `FreshAutoResetWrapper.after_step` fed a hand-made "done" state. The real
first step (bit-identity without sites, the site carried, obs == tokens after it) runs under slow (~30 s).
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import scene, sites
from envs.base_policy import NEAR_XY

B = 4
SUITE = "object"


@pytest.fixture(scope="module")
def batched():
    """make_batched envs [B]: the default, the same built with sites=None, and one at the training sites."""
    return dict(default=envs.make_batched(SUITE, B), none=envs.make_batched(SUITE, B, sites=None),
                train=envs.make_batched(SUITE, B, sites=sites.TRAIN_SITES))


@pytest.fixture(scope="module")
def site_envs(batched):
    return {name: e.unwrapped for name, e in batched.items()}


@pytest.fixture(scope="module")
def resets(batched):
    """The reset states [B] of each env from the same key (the same per-env episode keys)."""
    return {name: jax.jit(e.reset)(jax.random.key(3)) for name, e in batched.items()}


@pytest.fixture(scope="module")
def policy_fns(site_envs):
    """jit(vmap) of the base policy's tokens, perceived points and control (no physics)."""
    policy = site_envs["train"].base_policy
    return dict(tokens=jax.jit(jax.vmap(policy.tokens)), points=jax.jit(jax.vmap(policy.perceived_points)),
                control=jax.jit(jax.vmap(policy.control)), encode=jax.jit(jax.vmap(policy.encoder.encode)))


def _np(x):
    return np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)


def _with_shift(state, shift):
    """`state` seen through another camera: the same physics, info['view_shift'] = shift [B, 2]."""
    return state.replace(info=dict(state.info, view_shift=jnp.asarray(shift, jnp.float32)))


def _moved(data, delta):
    """Batched MJX data [B] with every object and region displaced by delta [B, 2] in xy (the gripper stays)."""
    q = data.qpos
    for i in range(scene.NUM_OBJECTS):
        q = q.at[:, scene.OBJECT_QPOS0 + 7 * i:scene.OBJECT_QPOS0 + 7 * i + 2].add(delta)
    return data.replace(qpos=q, mocap_pos=data.mocap_pos.at[:, :, :2].add(delta[:, None]))


# ---- without sites: what ENV_VERSION 5 produced --------------------------------------------------------------------
def test_no_sites_is_bit_identical_to_the_default(site_envs, resets):
    assert site_envs["none"].sites is None and site_envs["default"].sites is None
    a, b = resets["default"], resets["none"]
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    np.testing.assert_array_equal(np.asarray(a.pipeline_state.qpos), np.asarray(b.pipeline_state.qpos))
    assert set(a.info) == set(b.info)
    for k in a.info:
        np.testing.assert_array_equal(_np(a.info[k]), _np(b.info[k]), err_msg=k)
    assert b.info["site"].dtype == jnp.int32 and np.all(np.asarray(b.info["site"]) == 0)
    assert b.info["view_shift"].shape == (B, 2) and b.info["view_shift"].dtype == jnp.float32
    assert np.all(np.asarray(b.info["view_shift"]) == 0.0)
    assert envs.ENV_VERSION == 6


def test_site_draw_keeps_the_task_layout_and_noise(resets):
    """The site comes from a fourth split of the reset key: the same key gives the same physical episode."""
    a, s = resets["default"], resets["train"]
    np.testing.assert_array_equal(np.asarray(a.pipeline_state.qpos), np.asarray(s.pipeline_state.qpos))
    for k in ("task_id", "layout", "episode_noise", "target_obj", "target_region"):
        np.testing.assert_array_equal(np.asarray(a.info[k]), np.asarray(s.info[k]), err_msg=k)
    assert not np.allclose(np.asarray(a.obs), np.asarray(s.obs))  # ... seen through another camera


def test_step_carries_site_and_shift(site_envs, resets):
    env_strip = envs.FreshAutoResetWrapper.strip
    """`step` copies info: the traced step (no compile) returns the site and its shift with their shapes."""
    env, state = site_envs["train"], resets["train"]
    one = jax.tree.map(lambda x: x[0], env_strip(state))
    out = jax.eval_shape(env.step, one, jnp.zeros(env.action_shape))
    assert out.info["site"].shape == () and out.info["site"].dtype == jnp.int32
    assert out.info["view_shift"].shape == (2,) and out.info["view_shift"].dtype == jnp.float32


# ---- the sites and their shifts ------------------------------------------------------------------------------------
def test_sites_in_range_and_shift_deterministic(resets):
    s = resets["train"]
    first, count = sites.TRAIN_SITES
    ids = np.asarray(s.info["site"])
    assert s.info["site"].dtype == jnp.int32 and np.all((ids >= first) & (ids < first + count))
    # deterministic per site (up to float rounding between two compiled programs)
    np.testing.assert_allclose(np.asarray(s.info["view_shift"]), np.asarray(jax.vmap(sites.view_shift)(ids)), rtol=1e-6)
    drawn = np.asarray(jax.jit(jax.vmap(lambda k: sites.draw_site(k, sites.HELD_OUT_SITES)))(
        jax.random.split(jax.random.key(0), 512)))
    lo, n = sites.HELD_OUT_SITES
    assert drawn.min() == lo and drawn.max() == lo + n - 1  # the whole range, nothing outside it
    train = jnp.arange(first, first + count, dtype=jnp.int32)
    shifts = np.asarray(jax.jit(jax.vmap(sites.view_shift))(train))  # traced int32 sites
    np.testing.assert_allclose(shifts[:3], np.stack([np.asarray(sites.view_shift(i)) for i in range(3)]), rtol=1e-6)
    np.testing.assert_array_equal(shifts, np.asarray(jax.jit(jax.vmap(sites.view_shift))(train)))
    assert shifts.dtype == np.float32 and shifts.shape == (count, 2)
    assert np.all(np.linalg.norm(shifts, axis=-1) <= sites.SITE_SHIFT_MAX + 1e-6)
    assert len({tuple(x) for x in shifts.tolist()}) == count  # every site its own shift
    assert 0.5 * sites.SITE_SHIFT_STD < np.std(shifts) < 1.5 * sites.SITE_SHIFT_STD
    # a grasp that really is on the object is seen at most the shift away: still taken for a grasp of it
    assert sites.SITE_SHIFT_MAX <= NEAR_XY - 0.004


def test_held_out_and_training_sites_are_disjoint():
    (ft, ct), (fh, ch) = sites.TRAIN_SITES, sites.HELD_OUT_SITES
    assert sites.disjoint(sites.TRAIN_SITES, sites.HELD_OUT_SITES)
    assert not set(range(ft, ft + ct)) & set(range(fh, fh + ch))
    assert not sites.disjoint((0, 10), (9, 3))
    shift = jax.jit(jax.vmap(sites.view_shift))
    held, train = np.asarray(shift(jnp.arange(fh, fh + ch))), np.asarray(shift(jnp.arange(ft, ft + ct)))
    assert np.min(np.linalg.norm(held[:, None] - train[None], axis=-1)) > 0  # unseen calibrations


def test_sites_option_validation_and_spec_identity():
    with pytest.raises(ValueError, match="sites"):
        envs.make(SUITE, sites=(0, 0))
    with pytest.raises(ValueError, match="sites"):
        envs.make(SUITE, sites=5)
    assert envs.make(SUITE, sites=[0, 64]).sites == (0, 64)  # a list, as read back from JSON
    assert envs.make_batched(SUITE, B, sites=sites.HELD_OUT_SITES).unwrapped.sites == sites.HELD_OUT_SITES
    spec = envs.spec(SUITE, horizon=5, sites=sites.TRAIN_SITES)
    assert spec.identity["overrides"] == dict(horizon=5, sites=list(sites.TRAIN_SITES))
    assert json.loads(json.dumps(spec.identity)) == spec.identity  # identities are written to JSON and compared
    assert envs.spec(SUITE, sites=None).identity == envs.spec(SUITE).identity
    assert spec.make_env(B).unwrapped.sites == sites.TRAIN_SITES


# ---- the camera: tokens and the base policy's perception -----------------------------------------------------------
def test_two_cameras_on_one_physical_state(resets, policy_fns):
    """Gripper, object-state, finger, motion and table tokens are the same through any camera; the object-to-gripper
    tokens are not; the object-to-region offsets only up to rounding (objects and regions are shifted alike)."""
    state = resets["train"]
    data = state.pipeline_state
    shift = np.asarray(state.info["view_shift"])
    assert np.all(np.linalg.norm(shift, axis=-1) > 1e-3)
    enc = policy_fns["encode"]
    a = np.asarray(enc(data, jnp.asarray(shift)))
    b = np.asarray(enc(data, jnp.asarray(-shift)))
    same = [0, 1, 2, 3, 4, 13, 14, 15]
    np.testing.assert_array_equal(a[:, same], b[:, same])
    np.testing.assert_allclose(a[:, 5:9], b[:, 5:9], atol=1e-5)
    assert np.all(np.abs(a[:, 9:13] - b[:, 9:13]).max(axis=-1) > 1e-2)  # object relative to the gripper
    # no shift and a zero shift see what the encoder saw before sites (in the default env's own program)
    np.testing.assert_allclose(np.asarray(enc(data, jnp.zeros((B, 2)))), np.asarray(resets["default"].obs),
                               rtol=1e-6, atol=1e-6)
    # the frozen base policy's tokens are the env's obs, through the site's camera (the env computed them in its own
    # program, which XLA fuses its own way: equal to float32 rounding rather than bit for bit)
    np.testing.assert_allclose(np.asarray(policy_fns["tokens"](state)), np.asarray(state.obs), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a, np.asarray(state.obs), rtol=1e-6, atol=1e-6)


def test_base_policy_perceives_through_the_site_camera(resets, policy_fns):
    """At a site the perceived grasp and placement points move by exactly the shift (vs. no site), so the base
    aligns the gripper with where the camera sees the object."""
    state = resets["train"]
    shift = np.asarray(state.info["view_shift"])
    p_site, r_site = (np.asarray(x) for x in policy_fns["points"](state))
    p_none, r_none = (np.asarray(x) for x in policy_fns["points"](_with_shift(state, np.zeros((B, 2)))))
    np.testing.assert_allclose(p_site - p_none, shift, atol=1e-6)
    np.testing.assert_allclose(r_site - r_none, shift, atol=1e-6)
    # without sites the points are those of the default env's (ENV_VERSION 5) state
    p_def, r_def = (np.asarray(x) for x in policy_fns["points"](resets["default"]))
    np.testing.assert_array_equal(p_none, p_def)
    np.testing.assert_array_equal(r_none, r_def)


def test_one_frame_cannot_tell_two_sites_apart(resets, policy_fns):
    """World A at site a, and world B = A with objects and regions moved by shift_a - shift_b at site b: the frames
    (tokens) agree and so do the base policy's beliefs and control, though the objects really stand elsewhere; only
    experience of the site (where the grasp really happened) can tell the two apart."""
    a = resets["train"]
    shift_a = np.asarray(a.info["view_shift"])
    shift_b = shift_a[::-1].copy()  # another site's shift for every env
    assert np.all(np.linalg.norm(shift_a - shift_b, axis=-1) > 1e-3)
    b = _with_shift(a.replace(pipeline_state=_moved(a.pipeline_state, jnp.asarray(shift_a - shift_b))), shift_b)
    np.testing.assert_allclose(np.asarray(policy_fns["encode"](b.pipeline_state, b.info["view_shift"])),
                               np.asarray(a.obs), atol=2e-5)
    for x, y in zip(policy_fns["points"](a), policy_fns["points"](b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    keys = jax.random.split(jax.random.key(9), B)
    np.testing.assert_allclose(np.asarray(policy_fns["control"](a, keys)), np.asarray(policy_fns["control"](b, keys)),
                               atol=1e-4)
    true_a = np.asarray(a.pipeline_state.qpos)[:, scene.OBJECT_QPOS0:scene.OBJECT_QPOS0 + 2]
    true_b = np.asarray(b.pipeline_state.qpos)[:, scene.OBJECT_QPOS0:scene.OBJECT_QPOS0 + 2]
    np.testing.assert_allclose(true_b - true_a, shift_a - shift_b, atol=1e-6)


def test_auto_reset_keeps_the_fresh_site(batched, resets, policy_fns):
    """FreshAutoResetWrapper: a finished env restarts with its fresh site and shift, the others keep theirs."""
    env, state = batched["train"], resets["train"]
    done = jnp.array([1.0, 0.0, 1.0, 0.0])
    out = jax.jit(env.after_step)(state, env.strip(state).replace(done=done))
    episode = jax.vmap(jax.random.split)(state.info["reset_rng"])[:, 1]  # the keys after_step resets with
    fresh = jax.jit(jax.vmap(lambda k: sites.draw_site(jax.random.split(k, 4)[3], sites.TRAIN_SITES)))(episode)
    keep = np.asarray(done) < 0.5
    got, was = np.asarray(out.info["site"]), np.asarray(state.info["site"])
    np.testing.assert_array_equal(got[keep], was[keep])
    np.testing.assert_array_equal(got[~keep], np.asarray(fresh)[~keep])
    np.testing.assert_array_equal(np.asarray(out.info["view_shift"])[keep], np.asarray(state.info["view_shift"])[keep])
    np.testing.assert_allclose(np.asarray(out.info["view_shift"]), np.asarray(jax.vmap(sites.view_shift)(got)),
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(policy_fns["tokens"](out)), np.asarray(out.obs), atol=1e-6)


# ---- a real step (compiles the MJX step: slow) ---------------------------------------------------------------------
@pytest.mark.slow
def test_first_step_without_sites_is_bit_identical_and_sites_carry(site_envs, resets):
    action = jax.random.uniform(jax.random.key(1), (B,) + site_envs["default"].action_shape, minval=-1, maxval=1)
    a = jax.jit(jax.vmap(site_envs["default"].step))(resets["default"], action)
    b = jax.jit(jax.vmap(site_envs["none"].step))(resets["none"], action)
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    for k in a.info:
        np.testing.assert_array_equal(_np(a.info[k]), _np(b.info[k]), err_msg=k)
    env, s0 = site_envs["train"], resets["train"]
    s1 = jax.jit(jax.vmap(env.step))(s0, action)  # the bookkeeping entries of the wrapper are carried along
    np.testing.assert_array_equal(np.asarray(s1.info["site"]), np.asarray(s0.info["site"]))
    np.testing.assert_array_equal(np.asarray(s1.info["view_shift"]), np.asarray(s0.info["view_shift"]))
    np.testing.assert_array_equal(np.asarray(s1.pipeline_state.qpos), np.asarray(a.pipeline_state.qpos))
    np.testing.assert_allclose(np.asarray(jax.vmap(env.base_policy.tokens)(s1)), np.asarray(s1.obs), atol=1e-6)
