"""``efn_jax.act``: key fusion -> retrieval -> actor -> a0 + Delta a, as user JAX code calls it (smoke shapes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax.learning import networks as nets
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import act, make_act_fn
from efn_jax.memory import bank as banklib
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.retrieval import retrieve

STEPS = 6  # steps per stored rollout
_append = jax.jit(banklib.append_rollout)


def _empty_bank(cfg):
    s = cfg.shapes
    return banklib.create(128, s.token_shape, s.action_shape, s.instruction_dim, 8, num_tasks=2)


def _instruction(cfg, task):
    return jax.random.normal(jax.random.key(100 + task), (cfg.shapes.instruction_dim,))


def _rollout(cfg, seed):
    s = cfg.shapes
    k1, k2 = jax.random.split(jax.random.key(seed))
    return (jax.random.normal(k1, (STEPS,) + s.token_shape),
            0.3 * jax.random.normal(k2, (STEPS,) + s.action_shape))


@pytest.fixture(scope="module")
def bank(cfg):
    b = _empty_bank(cfg)
    for seed, task in [(1, 0), (2, 0), (3, 1)]:
        tokens, actions = _rollout(cfg, seed)
        b = _append(b, tokens, actions, _instruction(cfg, task), True, task)
    return b


@pytest.fixture(scope="module")
def act_fn(params, bank, cfg):
    return make_act_fn(params, bank, cfg)


def _query(cfg, batch=(), seed=7):
    s = cfg.shapes
    k1, k2 = jax.random.split(jax.random.key(seed))
    tokens = jax.random.normal(k1, batch + s.token_shape)
    a0 = 0.3 * jax.random.normal(k2, batch + s.action_shape)
    instruction = jnp.broadcast_to(_instruction(cfg, 0), batch + (s.instruction_dim,))
    return tokens, a0, instruction


@pytest.mark.parametrize("batch, deterministic", [((), True), ((4,), True), ((4,), False)])
def test_shapes_and_residual_range(cfg, act_fn, batch, deterministic):
    tokens, a0, instruction = _query(cfg, batch)
    corrected, info = act_fn(tokens, a0, instruction, jax.random.key(1), deterministic=deterministic)
    assert corrected.shape == batch + cfg.shapes.action_shape and corrected.dtype == jnp.float32
    assert info.row.shape == info.prob.shape == info.valid.shape == info.residual_norm.shape == batch
    assert bool(jnp.all(info.valid)) and not bool(jnp.any(info.fallback))
    scale = residual_lib.scale(cfg)
    assert float(jnp.max(jnp.abs(info.residual))) <= scale
    np.testing.assert_allclose(corrected, a0 + info.residual, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(info.residual_norm, jnp.linalg.norm(info.residual.reshape(batch + (-1,)), axis=-1),
                               rtol=1e-5)
    assert bool(jnp.all((info.prob > 0) & (info.prob <= 1)))


def test_deterministic_act_equals_squashed_mean_by_hand(cfg, params, bank, act_fn):
    tokens, a0, instruction = _query(cfg, (4,))

    @jax.jit
    def by_hand(tokens, a0, instruction):
        found = retrieve(bank, mean_max_key(tokens), instruction, jax.random.key(0), cfg.retrieval,
                         deterministic=True)
        mean, _ = nets.Actor(cfg).apply(params, tokens, a0, bank.tokens[found.row], bank.actions[found.row])
        return a0 + residual_lib.scale(cfg) * jnp.tanh(mean), found.row

    expected, rows = by_hand(tokens, a0, instruction)
    # one unbatched instruction is broadcast to the batch
    corrected, info = act_fn(tokens, a0, instruction[0], jax.random.key(5), deterministic=True)
    np.testing.assert_array_equal(info.row, rows)
    np.testing.assert_allclose(corrected, expected, rtol=1e-6, atol=1e-7)


def test_query_equal_to_a_stored_step_retrieves_it(cfg, act_fn):
    tokens, actions = _rollout(cfg, 2)  # the second rollout of task 0 sits in slot 1
    _, info = act_fn(tokens[2], actions[2], _instruction(cfg, 0), jax.random.key(0))
    slot_len = 128 // 8
    assert int(info.row) == slot_len + 2 and int(info.successor) == slot_len + 3


@pytest.mark.parametrize("deterministic", [True, False])
def test_empty_bank_falls_back_to_base_action(cfg, params, deterministic):
    tokens, a0, instruction = _query(cfg, (4,))
    fn = make_act_fn(params, _empty_bank(cfg), cfg)
    corrected, info = fn(tokens, a0, instruction, jax.random.key(0), deterministic=deterministic)
    np.testing.assert_array_equal(corrected, a0)
    assert bool(jnp.all(info.fallback)) and not bool(jnp.any(info.valid))
    np.testing.assert_array_equal(info.residual_norm, 0.0)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in (info.prob, info.residual, corrected))


def test_bank_without_successors_falls_back(cfg, params):
    """A stored rollout of one step has no successor, so it is never a candidate (Sec. 3.2)."""
    tokens, actions = _rollout(cfg, 1)
    b = _append(_empty_bank(cfg), tokens, actions, _instruction(cfg, 0), True, 0, 1)  # length 1
    q_tokens, a0, instruction = _query(cfg, (4,))
    corrected, info = make_act_fn(params, b, cfg)(q_tokens, a0, instruction, jax.random.key(0))
    np.testing.assert_array_equal(corrected, a0)
    assert bool(jnp.all(info.fallback))


def test_direct_action_ablation_ignores_base_action(cfg, params, bank):
    direct = cfg.replace(method=dict(direct_action=True))
    tokens, a0, instruction = _query(cfg, (4,))
    fn = make_act_fn(params, bank, direct)
    corrected, info = fn(tokens, a0, instruction, jax.random.key(0))
    np.testing.assert_array_equal(corrected, info.residual)
    again, _ = fn(tokens, a0 + 10.0, instruction, jax.random.key(0))
    np.testing.assert_array_equal(again, corrected)


def test_shape_mismatch_is_a_clear_error(cfg, act_fn):
    tokens, a0, instruction = _query(cfg)
    with pytest.raises(ValueError, match="act expects tokens"):
        act_fn(tokens[:, :8], a0, instruction, jax.random.key(0))


def test_a_resact_policy_is_refused(cfg, params, bank):
    """A --no_retrieval run's actor was trained on (F_t - F_{t-1}, a_{t-1}); act() would feed it (F_hat, a_hat)."""
    tokens, a0, instruction = _query(cfg)
    resact = cfg.replace(method=dict(learner="resact", reward_source="env"))
    with pytest.raises(ValueError, match="ResAct-style policy"):
        make_act_fn(params, bank, resact)(tokens, a0, instruction, jax.random.key(0))


def test_act_inside_user_jit_scan_control_loop(cfg, params, bank, act_fn):
    """A user's control loop: their own jit(scan(...)) over time, vmap over envs, efn_jax.act on each env's
    state, and their frozen decode applied to the corrected latent action."""
    decode = lambda latent: jnp.tanh(latent.mean(-1))  # toy frozen action head: latent [T_a, D_a] -> control
    horizon, envs = 5, 4
    frames = jax.random.normal(jax.random.key(11), (horizon, envs) + cfg.shapes.token_shape)
    base_latents = 0.3 * jax.random.normal(jax.random.key(12), (horizon, envs) + cfg.shapes.action_shape)
    instructions = jnp.stack([_instruction(cfg, i % 2) for i in range(envs)])

    @jax.jit
    def control_loop(policy_params, experience, rng):
        def env_step(tokens, a0, instruction, key):
            corrected, info = act(policy_params, experience, tokens, a0, instruction, key, cfg, deterministic=True)
            return decode(corrected), info.row, info.residual_norm

        def step(carry, frame):
            rng, total = carry
            rng, sub = jax.random.split(rng)
            control, row, norm = jax.vmap(env_step)(*frame, instructions, jax.random.split(sub, envs))
            return (rng, total + control), (control, row, norm)

        init = (rng, jnp.zeros((envs, cfg.shapes.action_tokens)))
        return jax.lax.scan(step, init, (frames, base_latents))

    (_, total), (controls, rows, norms) = control_loop(params, bank, jax.random.key(3))
    assert controls.shape == (horizon, envs, cfg.shapes.action_tokens) and rows.shape == norms.shape == (horizon, envs)
    assert bool(jnp.all(jnp.isfinite(controls))) and bool(jnp.all(jnp.isfinite(total)))
    # vmapped inside the loop == batched calls outside it, step by step
    for t in range(horizon):
        corrected, info = act_fn(frames[t], base_latents[t], instructions, jax.random.key(0))
        np.testing.assert_allclose(controls[t], jax.vmap(decode)(corrected), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(rows[t], info.row)
