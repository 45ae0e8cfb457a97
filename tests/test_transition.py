"""The "transition" experience context (Sec. 3.3-3.4): the networks read the retrieved step, its successor F_hat+ and
the instruction l; a_hat may be the action executed at the retrieved step. Tiny shapes, no env."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax import config as config_lib
from efn_jax.learning import networks, sac
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import context, make_act_fn
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.retrieval import retrieve

STEP = config_lib.smoke().replace(shapes=dict(num_tokens=4, token_dim=16, action_tokens=2, action_dim=4,
                                              instruction_dim=8),
                                  network=dict(width=16, num_heads=1, encoder_layers=0, head_hidden=16))
TRANSITION = STEP.replace(method=dict(experience_context="transition"))
EXECUTED = TRANSITION.replace(method=dict(retrieved_action="executed"))


def _bank(seed=0, rollouts=4, steps=5):
    s = STEP.shapes
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(np.float32))
    bank = bank_lib.create(rollouts * steps, s.token_shape, s.action_shape, s.instruction_dim, rollouts, num_tasks=2)
    actions = f(rollouts, steps, *s.action_shape)
    instructions = jnp.tile(f(1, s.instruction_dim), (rollouts, 1))
    return bank_lib.append_rollouts(bank, f(rollouts, steps, *s.token_shape), actions, instructions,
                                    jnp.ones(rollouts, bool), jnp.zeros(rollouts, jnp.int32),
                                    jnp.full(rollouts, steps, jnp.int32), executed=actions + 1.0), instructions[0]


@pytest.fixture(scope="module")
def params():
    return networks.init_params(TRANSITION, jax.random.key(1))


def _perturb(params, scale=0.3):
    """Parameters with every leaf moved randomly, so that no input is ignored by the near-zero init of the heads."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(9), len(leaves))
    return jax.tree.unflatten(tree, [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])


def test_the_step_context_keeps_app_b3s_parameters_and_the_transition_one_adds_two_segments():
    step, transition = networks.abstract_params(STEP), networks.abstract_params(TRANSITION)
    actor = lambda p: p["actor"]["params"]
    critic = lambda p: p["critic"]["params"]["critics"]
    assert set(actor(transition)) - set(actor(step)) == {"instruction_proj"}
    assert actor(step)["context_segments"].shape[0] == 3 and actor(transition)["context_segments"].shape[0] == 5
    assert set(critic(transition)) - set(critic(step)) == {"instruction_proj"}


@pytest.mark.slow  # the actor's and critics' compile (act's test below covers the actor's path)
def test_the_transition_networks_read_the_successor_and_the_instruction(params):
    p = _perturb(params)
    ctx = networks.dummy_context(TRANSITION, (3,))
    rng = np.random.default_rng(0)
    ctx = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape).astype(np.float32)), ctx)

    @jax.jit
    def outputs(c):
        return (networks.policy_distribution(TRANSITION, p["actor"], c)[0],
                sac.q_values(TRANSITION, p["critic"], c, jnp.zeros_like(c.base_action)))

    mean, q = outputs(ctx)
    for field in ("ret_next_tokens", "instruction"):
        moved_mean, moved_q = outputs(ctx._replace(**{field: getattr(ctx, field) + 1.0}))
        assert float(jnp.max(jnp.abs(moved_mean - mean))) > 1e-4, field
        assert float(jnp.max(jnp.abs(moved_q - q))) > 1e-4, field


@pytest.mark.slow  # act's own compile with the transition context (~15 s); the context's inputs are checked above
@pytest.mark.parametrize("cfg", [TRANSITION, EXECUTED],
                         ids=["base_action", "executed_action"])
def test_act_hands_the_actor_the_retrieved_step_its_successor_and_l(params, cfg):
    bank, instruction = _bank()
    actor = _perturb(params)["actor"]
    s = cfg.shapes
    rng = np.random.default_rng(1)
    tokens = jnp.asarray(rng.normal(size=(3,) + s.token_shape).astype(np.float32))
    a0 = jnp.asarray(rng.normal(size=(3,) + s.action_shape).astype(np.float32))
    key = jax.random.key(0)
    got, info = make_act_fn(actor, bank, cfg)(tokens, a0, instruction, key)
    found = jax.jit(retrieve, static_argnames=("config", "deterministic"))(
        bank, mean_max_key(tokens), jnp.broadcast_to(instruction, (3, s.instruction_dim)),
        jax.random.split(key)[0], config=cfg.retrieval, deterministic=True)
    assert bool(found.valid.all())
    np.testing.assert_array_equal(np.asarray(info.row), np.asarray(found.row))
    succ = np.asarray(bank.successor)[np.asarray(found.row)]
    stored = bank.executed if cfg.method.retrieved_action == "executed" else bank.actions
    instructions = jnp.broadcast_to(instruction, (3, s.instruction_dim))
    mean, _ = jax.jit(networks.Actor(cfg).apply)(actor, tokens, a0, bank.tokens[found.row], stored[found.row],
                                                 bank.tokens[succ], instructions)
    want = a0 + residual_lib.scale(cfg) * jnp.tanh(mean)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
    # the executed actions (stored + 1) are what the context's a_hat holds
    ctx = context(cfg, bank, tokens, a0, found.row, instruction=instruction)
    np.testing.assert_array_equal(np.asarray(ctx.ret_action), np.asarray(stored[found.row]))
    np.testing.assert_array_equal(np.asarray(ctx.ret_next_tokens), np.asarray(bank.tokens[succ]))


def test_a_bad_context_name_is_a_one_line_error():
    with pytest.raises(ValueError, match="experience_context must be one of"):
        STEP.replace(method=dict(experience_context="future"))
    with pytest.raises(ValueError, match="retrieved_action must be one of"):
        STEP.replace(method=dict(retrieved_action="oracle"))
