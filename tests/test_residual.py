"""The residual in control units (efn_jax.learning.residual): a start that cannot harm and a bound that means the same on the
scripted and on the learned (BC) base policy.

* At initialisation the deterministic EFN executes exactly the base action, on both bases and in every training
  preset (the mean head starts at zero).
* ``decoder_gain`` agrees with a float64 central-difference Jacobian of each base's decoder, and is the scripted
  codec's 1/4 exactly.
* With the derived latent scale the initial exploration moves the executed control by about the same amount on
  both bases, at most ``EXPLORATION_STD`` of the bound (RMS); the BC base's head moved ~3x more per latent unit
  before the scale was derived from it.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from efn_jax import config as config_lib
from efn_jax.learning import networks
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import act
from efn_jax.memory import bank as bank_lib

N = 64  # base actions per check


@pytest.fixture(scope="module")
def scripted():
    return envs.make("object").base_policy


@pytest.fixture(scope="module")
def bases(scripted):
    """{name: (decode, base latent actions [N, T_a, D_a])}: the scripted codec at encoded controls, the shipped BC
    head at layer-normalised latents (its latent actions have unit variance per token)."""
    bc = envs.bc_policy.shipped()
    controls = jax.random.uniform(jax.random.key(0), (N, 4, 4), minval=-0.9, maxval=0.9)
    return dict(scripted=(scripted.decode, scripted.encode(controls)),
                bc=(bc.decode, jax.random.normal(jax.random.key(1), (N,) + bc.shapes.action_shape)))


def _numeric_gain(decode, latents, eps=1e-3) -> float:
    """The mean top singular value of the per-token Jacobian by central differences, in float64."""
    latents = np.asarray(latents, np.float64)
    n, t, d = latents.shape
    steps = eps * np.eye(d)[:, None, None, :]  # [D_a, 1, 1, D_a]: one latent entry moved at every token at once
    plus = np.asarray(jax.vmap(decode)(jnp.asarray(latents[None] + steps, jnp.float32).reshape(-1, t, d)))
    minus = np.asarray(jax.vmap(decode)(jnp.asarray(latents[None] - steps, jnp.float32).reshape(-1, t, d)))
    jac = ((plus - minus).astype(np.float64) / (2 * eps)).reshape(d, n, t, -1)  # [D_a, N, T_a, ctrl]
    jac = np.moveaxis(jac, 0, -1)  # [N, T_a, ctrl, D_a]: each token decodes from its own latent alone
    return float(np.mean(np.linalg.svd(jac, compute_uv=False)[..., 0]))


def test_decoder_gain_matches_a_numeric_jacobian(bases):
    decode, latents = bases["scripted"]
    assert residual_lib.decoder_gain(decode, latents) == pytest.approx(0.25, rel=1e-6)
    for name, (decode, latents) in bases.items():
        assert residual_lib.decoder_gain(decode, latents) == pytest.approx(_numeric_gain(decode, latents), rel=2e-3), name


def test_the_scripted_codec_states_the_gain_of_its_jacobian(bases, scripted):
    """Where no control clips, the Jacobian's gain is the one the scripted base policy states (``control_gain``),
    at which a run converts its bound; a config no run has derived reads its bound at that same gain."""
    decode, latents = bases["scripted"]
    assert scripted.control_gain == config_lib.REFERENCE_GAIN == 0.25
    assert residual_lib.decoder_gain(decode, latents) == pytest.approx(scripted.control_gain, rel=1e-6)
    config = config_lib.fast()
    assert residual_lib.derive_scale(config, None, None, scripted.control_gain)[0].network.residual_scale == \
        residual_lib.scale(config) == config.network.residual_bound / 0.25


@pytest.mark.parametrize("preset", ["default", "fast", "sites"])
def test_efn_at_init_executes_the_base_action_exactly(bases, preset):
    config = config_lib.get_preset(preset)
    params = networks.init_actor(config, jax.random.key(3))
    s = config.shapes
    k = jax.random.split(jax.random.key(4), 3)
    tokens = jax.random.normal(k[0], (8,) + s.token_shape)
    instruction = jax.random.normal(k[1], (s.instruction_dim,))
    bank = bank_lib.create(8 * 4, s.token_shape, s.action_shape, s.instruction_dim, 4)
    bank = bank_lib.append_rollout(bank, jax.random.normal(k[2], (8,) + s.token_shape),
                                   jax.random.normal(k[2], (8,) + s.action_shape), instruction, True, 0)
    for name, (decode, latents) in bases.items():
        derived, _ = residual_lib.derive_scale(config, decode, latents)
        base = latents[:8]
        executed, info = act(params, bank, tokens, base, instruction, jax.random.key(5), derived)
        assert bool(jnp.all(info.valid)), "every step retrieved a row: the residual was applied"
        np.testing.assert_array_equal(np.asarray(executed), np.asarray(base), err_msg=f"{preset} on {name}")
        np.testing.assert_array_equal(np.asarray(decode(executed)), np.asarray(decode(base)))


def test_initial_exploration_moves_both_bases_alike_within_the_bound(bases):
    config = config_lib.get_preset("fast")
    bound, moved = config.network.residual_bound, {}
    mean = jnp.zeros((N,) + config.shapes.action_shape)
    log_std = jnp.full_like(mean, config.network.init_log_std)  # the log-std head's bias at init
    for name, (decode, latents) in bases.items():
        derived, gain = residual_lib.derive_scale(config, decode, latents)
        residual, _ = residual_lib.sample(mean, log_std, jax.random.key(6), residual_lib.scale(derived))
        moved[name] = float(jnp.sqrt(jnp.mean(jnp.square(decode(latents + residual) - decode(latents)))))
        assert moved[name] <= 1.1 * config_lib.EXPLORATION_STD * bound, (name, moved[name])
        underived = residual * (residual_lib.scale(config) / residual_lib.scale(derived))
        moved[name + "_latent_0.5"] = float(jnp.sqrt(jnp.mean(jnp.square(decode(latents + underived)
                                                                          - decode(latents)))))
    assert 0.5 < moved["bc"] / moved["scripted"] < 2.0, moved
    # the latent range the fixed scene used before (0.5) moves the BC head well past the bound's noise
    assert moved["bc_latent_0.5"] > 2 * config_lib.EXPLORATION_STD * bound, moved
