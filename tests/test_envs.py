"""Tests of the MJX tabletop suites and their frozen base policy (CPU, real MJX, no mocks).

Compile budget: every program that contains the MJX step costs ~30 s to compile here, so there is
exactly one: `step_fn` (jit(vmap) of the env step driven by a given action chunk or by the base
policy), jitted once in a module-scoped fixture with constant shapes (B envs) and shared by every
suite (the step does not depend on the suite: horizons live in state.info). The auto-reset wrapper
is tested through its `after_step`, with `step_fn` as the inner step.
"""
from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import scene, success, tasks
from envs.base_policy import PHASES
from envs.layout import sample_layout

B = 4  # envs per batch in every test (constant shapes -> one compile per function)
SUITES = envs.list_suites()


@pytest.fixture(scope="module")
def suite_envs():
    return {s: envs.make(s) for s in SUITES}


@pytest.fixture(scope="module")
def reset_fns(suite_envs):
    return {s: jax.jit(lambda keys, e=e: jax.vmap(e.reset)(keys)) for s, e in suite_envs.items()}


@pytest.fixture(scope="module")
def step_fn(suite_envs):
    """jit(vmap(step)) driven by a given action chunk or by the base policy (use_policy)."""
    env = suite_envs["spatial"]  # the step is the same for every suite (horizon lives in info)
    policy = env.base_policy

    def one(state, action, key, use_policy):
        base = policy.decode(policy.latent_action(state, key))
        return env.step(state, jnp.where(use_policy, base, action))

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))


@pytest.fixture(scope="module")
def check_fn(suite_envs):
    """jit of (success, subgoals) of one constructed MJX data."""
    env = suite_envs["spatial"]
    return jax.jit(lambda d, o, r: (env.is_success(d, o, r), env.subgoals(d, o, r)))


def _keys(seed, n=B):
    return jax.random.split(jax.random.key(seed), n)


def _zero_action(env):
    return jnp.zeros((B,) + env.action_shape)


# ---- registry ---------------------------------------------------------------------------------
def test_registry_lists_suites_and_tasks():
    assert SUITES == ("spatial", "object", "goal", "long")
    counts = {s: len(envs.list_tasks(s)) for s in SUITES}
    assert counts["spatial"] >= 4 and counts["object"] >= 4 and counts["goal"] >= 4 and counts["long"] >= 3
    assert len(envs.list_tasks()) == tasks.NUM_TASKS
    assert all(t.instruction for t in tasks.TASKS)
    assert all(t.num_stages == 2 for t in tasks.TASKS if t.suite == "long")


def test_make_by_task_name():
    full = envs.list_tasks("goal")[1]
    assert tuple(envs.make(full).task_ids) == (tasks.task_ids("goal")[1],)
    bare = full.split("/")[1]
    assert tuple(envs.make(bare).task_ids) == (tasks.task_ids("goal")[1],)


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as err:
        envs.make("no_such_task")
    msg = str(err.value)
    assert "spatial" in msg and envs.list_tasks("long")[0] in msg
    with pytest.raises(ValueError):
        envs.list_tasks("nope")
    with pytest.raises(TypeError):
        envs.make("goal", no_such_override=1)


def test_warp_backend_without_warp_lang_says_how_to_install(monkeypatch):
    """Without an importable warp-lang, asking for the Warp backend names the cause and the extra to install."""
    monkeypatch.setitem(sys.modules, "warp", None)  # makes ``import warp`` raise ImportError
    why = scene.warp_missing()
    assert why is not None and "ModuleNotFoundError" in why and "pip install -e '.[warp]'" in why
    with pytest.raises(ImportError, match=r"Warp backend cannot run here: warp-lang is not importable"):
        scene.load_model.__wrapped__(impl="warp")
    with pytest.raises(ValueError, match="unknown MJX backend 'cuda'; valid: jax, warp"):
        scene.load_model(impl="cuda")


# ---- reset / step -----------------------------------------------------------------------------
@pytest.mark.parametrize("suite", SUITES)
def test_suite_resets_and_steps_under_jit_vmap(suite, suite_envs, reset_fns, step_fn):
    env = suite_envs[suite]
    state = reset_fns[suite](_keys(0))
    assert state.obs.shape == (B, 16, 64)
    assert set(np.asarray(state.info["task_id"]).tolist()) <= set(env.task_ids.tolist())
    assert np.all(np.asarray(state.info["steps"]) == 0)
    action = jax.random.uniform(jax.random.key(1), (B,) + env.action_shape, minval=-1, maxval=1)
    nxt = step_fn(state, action, _keys(2), False)
    assert nxt.obs.shape == (B, 16, 64) and np.all(np.isfinite(np.asarray(nxt.obs)))
    assert np.all(np.asarray(nxt.info["steps"]) == 1)
    assert np.all(np.isfinite(np.asarray(nxt.pipeline_state.qpos)))
    assert not np.any(np.asarray(nxt.info["action_invalid"]))
    assert nxt.reward.shape == (B,) and nxt.done.shape == (B,)
    assert nxt.metrics["success"].shape == (B,)


def test_same_key_same_trajectory(suite_envs, reset_fns, step_fn):
    env = suite_envs["object"]

    def run(seed):
        s = reset_fns["object"](_keys(seed))
        for t in range(3):
            s = step_fn(s, _zero_action(env), _keys(100 + t), True)
        return s

    a, b, c = run(5), run(5), run(6)
    np.testing.assert_array_equal(np.asarray(a.pipeline_state.qpos), np.asarray(b.pipeline_state.qpos))
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    assert not np.allclose(np.asarray(a.pipeline_state.qpos), np.asarray(c.pipeline_state.qpos))


def test_layouts_are_randomised(suite_envs):
    env = suite_envs["spatial"]
    lay = jax.jit(jax.vmap(lambda k: sample_layout(k, env.task_table, 0, env.scene.object_half_sizes)))(_keys(3, 16))
    pos = np.asarray(lay["obj_pos"])
    assert np.std(pos[:, :, :2], axis=0).min() > 0.005  # positions jittered
    assert len({tuple(p) for p in np.asarray(lay["perm"])}) > 1  # spatial: object->slot maps vary
    # no two objects start overlapping
    d = np.linalg.norm(pos[:, :, None, :2] - pos[:, None, :, :2], axis=-1) + np.eye(4) * 9
    assert d.min() > 0.06


@pytest.mark.parametrize("bad", [np.nan, np.inf, 7.0])
def test_invalid_actions_are_clipped_and_flagged(bad, suite_envs, reset_fns, step_fn):
    env = suite_envs["goal"]
    state = reset_fns["goal"](_keys(0))
    action = np.zeros((B,) + env.action_shape, np.float32)
    action[0, 1, 2] = bad
    action[1, :, 0] = -bad if np.isfinite(bad) else bad
    nxt = step_fn(state, jnp.asarray(action), _keys(1), False)
    flags = np.asarray(nxt.info["action_invalid"])
    assert flags[0] and flags[1] and not flags[2] and not flags[3]
    np.testing.assert_array_equal(np.asarray(nxt.metrics["action_invalid"]), flags.astype(np.float32))
    for leaf in (nxt.pipeline_state.qpos, nxt.pipeline_state.qvel, nxt.obs, nxt.pipeline_state.ctrl):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert not np.any(np.asarray(nxt.info["physics_error"]))


# ---- success detector on constructed states ---------------------------------------------------
def _placed_state(env, dz=0.0, dx=0.0, finger=0.0, vel=0.0):
    """Red cube (object 0) placed at the centre of the red plate (region 0), all at rest."""
    half = env.scene.object_half_sizes
    obj = np.stack([np.r_[tasks.SLOT_XY[i], half[i, 2]] for i in range(4)]).astype(np.float32)
    reg = np.c_[tasks.REGION_XY, np.full(4, scene.REGION_Z)].astype(np.float32)
    obj[0, :2] = reg[0, :2] + np.array([dx, 0.0])
    obj[0, 2] += dz
    quat = np.tile(np.array([1.0, 0, 0, 0], np.float32), (4, 1))
    data = scene.set_layout(env._template, jnp.array([0.0, 0.0, 0.2]), jnp.asarray(obj), jnp.asarray(quat),
                            jnp.asarray(reg))
    qpos = data.qpos.at[scene.FINGER_QPOS].set(finger)
    qvel = data.qvel.at[scene.OBJECT_QVEL0].set(vel)
    return data.replace(qpos=qpos, qvel=qvel)


@pytest.mark.parametrize("case,expected", [
    (dict(), True),
    (dict(dx=scene.REGION_RADIUS - 0.005), True),
    (dict(dx=scene.REGION_RADIUS + 0.005), False),
    (dict(dz=0.03), False),
    (dict(finger=0.03), False),
    (dict(vel=0.2), False),
])
def test_success_detector(case, expected, suite_envs, check_fn):
    data = _placed_state(suite_envs["spatial"], **case)
    ok, _ = check_fn(data, jnp.array([0, -1]), jnp.array([0, -1]))
    assert bool(ok) is expected


def test_success_needs_both_stages(suite_envs, check_fn):
    data = _placed_state(suite_envs["long"])
    assert bool(check_fn(data, jnp.array([0, -1]), jnp.array([0, -1]))[0])
    ok, sub = check_fn(data, jnp.array([0, 1]), jnp.array([0, 1]))
    assert not bool(ok)  # the green box is not on the green plate
    np.testing.assert_array_equal(np.asarray(sub), [True, False])


def test_lowest_corner_of_tipped_box():
    half = jnp.array([[0.02, 0.02, 0.045]])
    tipped = jnp.array([[np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]])  # 90 deg about x
    low = success.lowest_corner_z(jnp.array([[0.0, 0.0, 0.02]]), tipped, half)
    np.testing.assert_allclose(np.asarray(low), [0.0], atol=1e-6)


# ---- base policy interface --------------------------------------------------------------------
def test_shapes_match_efn_config(suite_envs):
    from efn_jax.config import Shapes

    got = suite_envs["goal"].base_policy.shapes
    want = Shapes()
    for field in ("num_tokens", "token_dim", "action_tokens", "action_dim", "instruction_dim"):
        assert getattr(got, field) == getattr(want, field), field


def test_tokens_finite_with_configured_shape(suite_envs, reset_fns):
    env = suite_envs["goal"]
    state = reset_fns["goal"](_keys(0))
    tok = jax.vmap(env.base_policy.tokens)(state)
    assert tok.shape == (B, 16, 64) and np.all(np.isfinite(np.asarray(tok)))
    np.testing.assert_allclose(np.asarray(tok), np.asarray(state.obs), atol=1e-6)
    one = jax.tree.map(lambda x: x[0], state.pipeline_state)
    for n, c in [(20, 32), (8, 48)]:
        small = envs.make("goal", num_tokens=n, token_dim=c)
        assert small.observation_size == (n, c) and small.base_policy.shapes.token_shape == (n, c)
        out = jax.jit(small.encoder.encode)(one)
        assert out.shape == (n, c) and np.all(np.isfinite(np.asarray(out)))


def test_token_similarity_sees_2cm_moves(suite_envs, reset_fns):
    """The reward's Sinkhorn similarity must see a 2 cm move of the gripper or of an object."""
    from efn_jax.retrieval.similarity import sinkhorn_similarity

    env = suite_envs["spatial"]
    data = reset_fns["spatial"](_keys(4)).pipeline_state
    encode = jax.jit(jax.vmap(env.encoder.encode))
    sim = jax.jit(jax.vmap(sinkhorn_similarity))
    f0 = encode(data)
    for idx, floor in [(0, 0.01), (2, 0.01), (scene.OBJECT_QPOS0, 0.005), (scene.OBJECT_QPOS0 + 7 + 1, 0.005)]:
        moved = encode(data.replace(qpos=data.qpos.at[:, idx].add(0.02)))
        drop = 1.0 - np.asarray(sim(f0, moved))
        assert np.all(drop > floor), (idx, drop)
    assert np.all(np.asarray(sim(f0, f0)) > 0.999)


def test_codec_round_trip_and_scale(suite_envs):
    policy = suite_envs["goal"].base_policy
    a = jax.random.uniform(jax.random.key(0), (64, 4, 4), minval=-1, maxval=1)
    z = policy.encode(a)
    assert z.shape == (64,) + policy.shapes.action_shape
    np.testing.assert_allclose(np.asarray(policy.decode(z)), np.asarray(a), atol=1e-5)
    gain = policy.codec.scale
    np.testing.assert_allclose(np.linalg.norm(np.asarray(z), axis=-1), gain * np.linalg.norm(np.asarray(a), axis=-1),
                               rtol=1e-5)  # |z_t| = gain * |a_t| for every token
    assert np.all(np.abs(np.asarray(policy.decode(10.0 * z))) <= 1.0)


def test_codec_pooled_latent_holds_mean_control(suite_envs):
    """The critic mean-pools the action tokens (App. B.3): with the shared embedding, the pooled latent of any
    latent chunk (null directions included) projects exactly onto the chunk's mean control (float64 reference)."""
    policy = suite_envs["goal"].base_policy
    emb = np.asarray(policy.codec.embedding, np.float64)  # [T_a, ctrl, D_a]
    np.testing.assert_array_equal(emb, np.broadcast_to(emb[0], emb.shape))
    np.testing.assert_allclose(emb[0] @ emb[0].T, np.eye(emb.shape[1]), atol=1e-6)
    z = 0.1 * np.asarray(jax.random.normal(jax.random.key(3), (128,) + policy.shapes.action_shape), np.float64)
    controls = np.einsum("btd,cd->btc", z, emb[0]) / policy.codec.scale  # within [-1, 1]: no clipping
    pooled = z.mean(axis=1) @ emb[0].T / policy.codec.scale
    np.testing.assert_allclose(pooled, controls.mean(axis=1), atol=1e-12)
    np.testing.assert_allclose(np.asarray(policy.decode(jnp.asarray(z, jnp.float32))), controls, atol=1e-5)


def test_instruction_embeddings(suite_envs):
    policy = suite_envs["goal"].base_policy
    emb = np.stack([np.asarray(policy.instruction(i)) for i in range(tasks.NUM_TASKS)])
    assert emb.shape == (tasks.NUM_TASKS, 384) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=-1), 1.0, atol=1e-4)
    cos = emb @ emb.T
    assert np.max(cos - 2 * np.eye(len(cos))) < 0.999  # all instructions distinct
    assert policy.instruction_texts[0] == tasks.TASKS[0].instruction
    small = envs.make("goal", instruction_dim=128).base_policy
    assert small.instruction(3).shape == (128,)


def test_latent_action_decodes_to_control(suite_envs, reset_fns):
    policy = suite_envs["spatial"].base_policy
    state = reset_fns["spatial"](_keys(0))
    one = jax.tree.map(lambda x: x[0], state)

    @jax.jit
    def run(state, key):
        z = policy.latent_action(state, key)
        return z, policy.decode(z), policy.control(state, key), policy.phase(state)

    z, decoded, control, phase = run(one, jax.random.key(1))
    assert z.shape == (4, 16)
    np.testing.assert_allclose(np.asarray(decoded), np.asarray(control), atol=1e-5)
    assert PHASES[int(phase)] in ("approach", "rise")


# ---- the base policy at work ------------------------------------------------------------------
@pytest.mark.parametrize("suite", SUITES)
def test_base_policy_succeeds_sometimes(suite, suite_envs, reset_fns, step_fn):
    env = suite_envs[suite]
    state = reset_fns[suite](_keys(11))
    horizon = int(np.max(env.task_table.horizon[env.task_ids]))
    done_any = np.zeros(B, bool)
    succeeded = np.zeros(B, bool)
    for t in range(horizon):
        state = step_fn(state, _zero_action(env), _keys(1000 + t), True)
        ok = np.asarray(state.info["success"])
        succeeded |= ok & ~done_any
        done_any |= np.asarray(state.done) > 0.5
        assert np.all(np.isfinite(np.asarray(state.pipeline_state.qpos)))
        if succeeded.any():
            break
    assert succeeded.any(), f"base policy never succeeded on {suite}"
    assert np.all(np.asarray(state.reward)[np.asarray(state.info["success"])] == 1.0)


@pytest.mark.slow  # the wrapper's reset inside a jitted step compiles on its own (~10 s)
def test_auto_reset_wrapper_fresh_layouts(step_fn):
    """make_batched's auto-reset, driven by the base policy. Its step is strip -> inner step ->
    after_step; the inner step is the shared `step_fn` so that no extra MJX compile is needed."""
    env = envs.make_batched("goal", B)
    after = jax.jit(env.after_step)
    state = jax.jit(env.reset)(jax.random.key(0))
    first_layout = np.asarray(state.pipeline_state.qpos)
    assert np.all(~np.asarray(state.info["episode_done"]))
    ended, wins = 0, 0
    for t in range(55):
        nstate = step_fn(env.strip(state), _zero_action(env.unwrapped), _keys(2000 + t), True)
        state = after(state, nstate)
        done = np.asarray(state.info["episode_done"])
        if done.any():
            ended += int(done.sum())
            wins += int(np.asarray(state.info["last_success"])[done].sum())
            assert np.all(np.asarray(state.info["steps"])[done] == 0)  # already the next episode
            assert np.all(np.asarray(state.info["last_steps"])[done] >= 1)
            np.testing.assert_array_equal(np.asarray(state.reward)[done],
                                          np.asarray(state.info["last_success"])[done].astype(np.float32))
            qpos = np.asarray(state.pipeline_state.qpos)
            assert not np.allclose(qpos[done], first_layout[done])  # a fresh layout, not the first one
    assert ended >= B  # every env finished an episode (success or horizon 50)
    assert wins >= 1
    assert env.base_policy is env.unwrapped.base_policy


@pytest.mark.slow
def test_wrapper_step_matches_its_parts(step_fn):
    """The jitted full `FreshAutoResetWrapper.step` (one more MJX compile, hence slow) equals
    strip -> inner step -> after_step."""
    env = envs.make_batched("goal", B, horizon=3)
    state = jax.jit(env.reset)(jax.random.key(0))
    action = jnp.zeros((B,) + env.unwrapped.action_shape)
    full = jax.jit(env.step)
    after = jax.jit(env.after_step)
    a = b = state
    for _ in range(4):
        a = full(a, action)
        b = after(b, step_fn(env.strip(b), action, _keys(0), False))
        np.testing.assert_allclose(np.asarray(a.pipeline_state.qpos), np.asarray(b.pipeline_state.qpos), atol=1e-5)
    assert np.all(np.asarray(a.info["last_steps"]) == 3)  # horizon 3 reached, then a fresh episode
    assert np.all(np.asarray(a.info["steps"]) == 1)


@pytest.mark.slow  # its own MJX rollout compile and 110 decisions of the long suite (~30 s on a 2-core CPU)
def test_episode_progress_and_near_success_on_long():
    """run_episodes' sub-goal progress on the two-stage suite: a fraction of the 2 stages, 1 for a success, never
    below what the controller saw at the start of any decision of that episode."""
    from efn_jax.memory.collect import run_episodes

    n = 8
    env = envs.make_batched("long", n)
    horizon = int(np.max(env.unwrapped.task_table.horizon))

    def seen(env_state, base, memory, rng):  # the base policy, reporting the sub-goals met before each decision
        return base, memory, jnp.mean(env_state.info["subgoals"].astype(jnp.float32), axis=-1)

    eps = jax.jit(lambda r: run_episodes(env, env.base_policy, seen, (), n, horizon, r, record=False))(
        jax.random.key(4))
    progress, success, finished = (np.asarray(x) for x in (eps.progress, eps.success, eps.finished))
    assert progress.shape == (n,) and progress.dtype == np.float32
    assert set(np.unique(progress)) <= {0.0, 0.5, 1.0}
    assert np.all(progress[success] == 1.0)
    np.testing.assert_array_equal(np.asarray(eps.near_success()), finished & ~success & (progress > 0))
    before = np.asarray(eps.info)  # [T, E]; the first episode of env e spans its first steps[e] decisions
    first = np.arange(horizon)[:, None] < np.asarray(eps.steps)[None, :]
    reference = np.where(first, before, 0.0).max(axis=0)
    assert np.all(reference <= progress)
