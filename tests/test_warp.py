"""The suite envs on MJX's Warp backend (``envs.make_batched(..., impl="warp")``, ``train.py --physics warp``),
against the JAX backend on CPU. Warp keeps its contacts in arrays shared by all envs, so every per-env merge of
MJX data (the auto-reset, the blow-up guard) must go through ``mjx.Data.where``; these tests fail where one does not.
Warp's CPU kernels compile once per process (~30 s), so both backends' rollouts are jitted once per module."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

pytest.importorskip("warp", reason="the Warp backend needs warp-lang (the [warp] extra; in [dev])")

SLOW = pytest.mark.slow  # Warp's CPU kernels and both backends' rollouts compile in ~60 s on a 2-core CPU
E = 4
HORIZON = 3  # every episode ends at decision 3, so decision 3 returns fresh auto-reset states
DECISIONS = 4


def rollout(impl: str):
    """The base policy for DECISIONS decisions from one reset key: per-decision qpos, obs, episode_done, steps."""
    env = envs.make_batched("spatial", E, horizon=HORIZON, impl=impl)
    policy = env.base_policy

    def run(key):
        state = env.reset(key)

        def decide(s, k):
            latent = jax.vmap(policy.latent_action)(s, jax.random.split(k, E))
            s = env.step(s, jax.vmap(policy.decode)(latent))
            return s, (s.pipeline_state.qpos, s.obs, s.info["episode_done"], s.info["steps"])

        last, trace = jax.lax.scan(decide, state, jax.random.split(jax.random.fold_in(key, 1), DECISIONS))
        return state, last, trace

    return env, jax.jit(run)(jax.random.key(0))


@pytest.fixture(scope="module")
def both():
    return {impl: rollout(impl) for impl in ("jax", "warp")}


@SLOW
def test_warp_resets_like_jax(both):
    (_, (jax_first, _, _)), (_, (warp_first, _, _)) = both["jax"], both["warp"]
    np.testing.assert_array_equal(np.asarray(warp_first.pipeline_state.qpos), np.asarray(jax_first.pipeline_state.qpos))
    np.testing.assert_array_equal(np.asarray(warp_first.obs), np.asarray(jax_first.obs))


@SLOW
def test_warp_steps_like_jax_before_contacts_diverge(both):
    """The first decision (the gripper moving through free space) agrees to float32 solver noise: 6e-5 m measured;
    a wrong control, timestep or model would be off by millimetres. Later decisions may part (float32 contact
    solvers diverge), so only the first is compared."""
    qpos = {impl: np.asarray(both[impl][1][2][0]) for impl in both}
    assert np.max(np.abs(qpos["warp"][0] - qpos["jax"][0])) < 5e-4
    assert np.all(np.isfinite(qpos["warp"]))


@SLOW
def test_warp_auto_reset_gives_the_same_fresh_episodes(both):
    """At the horizon every env auto-resets from its key chain: the new episodes' states equal the JAX backend's
    exactly (the reset merge went through Data.where), and Warp's contact arrays are still the shared ones."""
    (_, (_, _, (jax_q, jax_obs, jax_done, jax_steps))) = both["jax"]
    warp_env, (_, warp_last, (warp_q, warp_obs, warp_done, warp_steps)) = both["warp"]
    t = HORIZON - 1
    assert np.all(np.asarray(warp_done[t])) and np.all(np.asarray(jax_done[t]))
    assert np.all(np.asarray(warp_steps[t]) == 0)
    np.testing.assert_array_equal(np.asarray(warp_q[t]), np.asarray(jax_q[t]))
    np.testing.assert_array_equal(np.asarray(warp_obs[t]), np.asarray(jax_obs[t]))
    ncon = envs.scene.make_data(envs.scene.load_model(), None)._impl.contact.dist.shape[0]
    assert warp_last.pipeline_state._impl.contact__dist.shape == (ncon * E,)  # all envs', not one per env
    assert warp_last.pipeline_state.qpos.shape[0] == E


@SLOW
def test_warp_blow_up_guard_keeps_the_previous_state(both):
    """A non-finite state in one env: that env keeps its previous state and flags physics_error; the others step."""
    env, (first, _, _) = both["warp"]
    data = first.pipeline_state
    broken = first.replace(pipeline_state=data.replace(qvel=data.qvel.at[0].set(jnp.nan)))
    nxt = jax.jit(env.step)(broken, jnp.zeros((E,) + env.unwrapped.action_shape))
    np.testing.assert_array_equal(np.asarray(nxt.info["physics_error"]), [True, False, False, False])
    np.testing.assert_array_equal(np.asarray(nxt.pipeline_state.qpos[0]), np.asarray(data.qpos[0]))
    assert np.all(np.isfinite(np.asarray(nxt.pipeline_state.qpos)))


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="unknown MJX backend 'mujoco'; valid: jax, warp"):
        envs.make("spatial", impl="mujoco")
