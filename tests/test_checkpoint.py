"""Exact-resume training checkpoints (orbax) and the exported policy directory (export_policy / load_policy)."""
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from efn_jax.learning.act import make_act_fn
from efn_jax.memory import bank as banklib
from efn_jax.running.checkpoint import (CONFIG_FILE, PARAMS_FILE, CheckpointError, all_steps, export_policy,
                                latest_step, load_policy, restore_checkpoint, save_checkpoint)

# ------------------------------------------------------------------------------- training state: exact resume


@struct.dataclass
class ToyState:
    """Shaped like the learner's state: params, optax states, log alpha, typed and raw keys, counters, replay."""

    params: dict
    target_params: dict
    opt_state: optax.OptState
    log_alpha: jax.Array
    rng: jax.Array  # typed key
    env_rngs: jax.Array  # [3] typed keys
    legacy_rng: jax.Array  # raw uint32 key data (the jax.random.PRNGKey form)
    step: jax.Array
    replay: dict
    tau: float = struct.field(pytree_node=False, default=0.5)


_OPT = optax.adam(1e-2)


def _init_state(seed: int) -> ToyState:
    k = jax.random.split(jax.random.key(seed), 3)
    params = {"w": jax.random.normal(k[0], (3, 4)), "b": jnp.zeros(4)}
    return ToyState(params=params, target_params=params, opt_state=_OPT.init(params),
                    log_alpha=jnp.float32(-1.0), rng=k[1], env_rngs=jax.random.split(k[2], 3),
                    legacy_rng=jax.random.key_data(jax.random.key(seed)), step=jnp.int32(0),
                    replay={"obs": jnp.zeros((8, 4), jnp.bfloat16), "size": jnp.int32(0)})


@jax.jit
def _train_step(state: ToyState) -> ToyState:
    """A stochastic update that consumes every key, so any restored bit that differs changes the future."""
    rng, noise_rng = jax.random.split(state.rng)
    legacy, legacy_noise = jax.random.split(state.legacy_rng)
    env_noise = jax.vmap(lambda k: jax.random.normal(k, (4,)))(state.env_rngs)
    x = jax.random.normal(noise_rng, (5, 3)) + jax.random.uniform(legacy_noise, (5, 3))
    loss = lambda p: jnp.mean((x @ p["w"] + p["b"] - env_noise.mean(0)) ** 2) * jnp.exp(state.log_alpha)
    grads = jax.grad(loss)(state.params)
    updates, opt_state = _OPT.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    target = jax.tree.map(lambda t, p: (1 - state.tau) * t + state.tau * p, state.target_params, params)
    replay = {"obs": state.replay["obs"].at[state.step % 8].set(env_noise[0].astype(jnp.bfloat16)),
              "size": jnp.minimum(state.replay["size"] + 1, 8)}
    return ToyState(params=params, target_params=target, opt_state=opt_state, log_alpha=state.log_alpha - 0.01,
                    rng=rng, env_rngs=jax.vmap(lambda k: jax.random.split(k)[0])(state.env_rngs),
                    legacy_rng=legacy, step=state.step + 1, replay=replay, tau=state.tau)


def _run(state, n):
    for _ in range(n):
        state = _train_step(state)
    return state


def _key_data(x):
    """A typed key's raw data; any other array as it is."""
    return jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x


def _assert_bitwise_equal(a, b):
    as_data = lambda t: jax.tree.map(_key_data, t)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(as_data(a)), jax.tree.leaves(as_data(b))):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_exact_resume(tmp_path):
    state = _run(_init_state(0), 3)
    save_checkpoint(tmp_path, 3, state)
    reference = _run(state, 4)
    restored = restore_checkpoint(tmp_path, _init_state(42))  # a fresh state with other values
    assert jax.random.key_impl(restored.rng) == jax.random.key_impl(state.rng)
    _assert_bitwise_equal(restored, state)
    _assert_bitwise_equal(_run(restored, 4), reference)


def test_restore_places_leaves_as_the_target_so_jit_reuses_its_program(tmp_path):
    """A restored state is placed like its target: uncommitted where the target is (jit outputs on one device),
    committed to the target's device where it is. So the program jit compiled for the fresh state runs the
    restored one without a second compile (a resumed train.py then finds its program in the persistent cache)."""
    step = jax.jit(_train_step.__wrapped__)
    fresh = step(_init_state(0))
    save_checkpoint(tmp_path, 1, fresh)
    restored = restore_checkpoint(tmp_path, step(_init_state(5)))
    assert all(not _key_data(x).committed for x in jax.tree.leaves(restored))
    compiled = step._cache_size()
    _assert_bitwise_equal(step(restored), step(fresh))
    assert step._cache_size() == compiled
    pinned = jax.device_put(fresh, jax.devices()[0])
    assert all(_key_data(x).committed for x in jax.tree.leaves(restore_checkpoint(tmp_path, pinned)))


def test_keep_latest_and_step_selection(tmp_path):
    state = _init_state(0)
    for step in range(1, 6):
        state = _train_step(state)
        save_checkpoint(tmp_path, step * 10, state, keep=3)
    assert all_steps(tmp_path) == [30, 40, 50] and latest_step(tmp_path) == 50
    assert int(restore_checkpoint(tmp_path, _init_state(1)).step) == 5
    assert int(restore_checkpoint(tmp_path, _init_state(1), step=30).step) == 3
    assert latest_step(tmp_path / "nothing_here") is None


def test_zero_size_leaves_round_trip(tmp_path):
    """mjx.Data holds zero-size arrays; orbax cannot store them, so they are rebuilt from the target."""
    state = {"x": jnp.arange(3.0), "empty": jnp.zeros((0, 4), jnp.int32), "key": jax.random.key(1)}
    save_checkpoint(tmp_path, 0, state)
    restored = restore_checkpoint(tmp_path, {"x": jnp.zeros(3), "empty": jnp.zeros((0, 4), jnp.int32),
                                             "key": jax.random.key(0)})
    _assert_bitwise_equal(restored, state)


def test_restore_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint found"):
        restore_checkpoint(tmp_path / "missing", _init_state(0))
    save_checkpoint(tmp_path, 1, _init_state(0))
    with pytest.raises(CheckpointError, match="no checkpoint for step 7"):
        restore_checkpoint(tmp_path, _init_state(0), step=7)
    with pytest.raises(CheckpointError, match="step 1 already exists"):
        save_checkpoint(tmp_path, 1, _init_state(0))
    save_checkpoint(tmp_path / "plain", 1, {"a": jnp.ones(2), "b": jnp.zeros(3)})
    with pytest.raises(CheckpointError, match=r"leaves the target lacks \['b'\]"):
        restore_checkpoint(tmp_path / "plain", {"a": jnp.ones(2)})
    bigger = _init_state(0).replace(replay={"obs": jnp.zeros((16, 4), jnp.bfloat16), "size": jnp.int32(0)})
    with pytest.raises(CheckpointError, match=r"replay/obs is bfloat16\[8, 4\], the target has bfloat16\[16, 4\]"):
        restore_checkpoint(tmp_path, bigger)


# ------------------------------------------------------------------------------- exported policy

@pytest.fixture(scope="module")
def bank(cfg):
    s = cfg.shapes
    b = banklib.create(128, s.token_shape, s.action_shape, s.instruction_dim, 8, num_tasks=2)
    append = jax.jit(banklib.append_rollout)
    for seed in range(3):
        k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
        b = append(b, jax.random.normal(k1, (6,) + s.token_shape), jax.random.normal(k2, (6,) + s.action_shape),
                   jax.random.normal(k3, (s.instruction_dim,)), seed != 1, seed % 2)
    return b


@pytest.fixture(scope="module")
def exported(cfg, params, bank, tmp_path_factory):
    return export_policy(tmp_path_factory.mktemp("export") / "policy", params, cfg, bank)


def _query(cfg, batch=(4,)):
    s = cfg.shapes
    k1, k2, k3 = jax.random.split(jax.random.key(9), 3)
    return (jax.random.normal(k1, batch + s.token_shape), jax.random.normal(k2, batch + s.action_shape),
            jax.random.normal(k3, batch + (s.instruction_dim,)))


def test_export_load_act_bitwise_identical(cfg, params, bank, exported):
    policy = load_policy(exported)
    assert policy.config == cfg
    _assert_bitwise_equal(policy.params, params)
    _assert_bitwise_equal(policy.bank, bank)
    original = make_act_fn(params, bank, cfg)
    tokens, a0, instruction = _query(cfg)
    for deterministic in (True, False):
        want = original(tokens, a0, instruction, jax.random.key(3), deterministic=deterministic)
        got = policy.act(tokens, a0, instruction, jax.random.key(3), deterministic=deterministic)
        _assert_bitwise_equal(got, want)
    again = make_act_fn(policy)(tokens, a0, instruction, jax.random.key(3))  # make_act_fn(LoadedPolicy)
    _assert_bitwise_equal(again, original(tokens, a0, instruction, jax.random.key(3)))


def test_export_refuses_to_overwrite_and_bad_inputs(cfg, params, bank, exported):
    with pytest.raises(CheckpointError, match="already exists"):
        export_policy(exported, params, cfg, bank)
    wider = cfg.replace(network=dict(width=64))
    with pytest.raises(CheckpointError, match="actor parameter"):
        export_policy(os.path.join(os.path.dirname(exported), "wider"), params, wider, bank)
    other_bank = banklib.create(16, (4, 8), cfg.shapes.action_shape, cfg.shapes.instruction_dim, 2)
    with pytest.raises(CheckpointError, match="bank token shape"):
        export_policy(os.path.join(os.path.dirname(exported), "other"), params, cfg, other_bank)


def _edit_manifest(path, edit):
    file = os.path.join(path, CONFIG_FILE)
    with open(file) as f:
        manifest = json.load(f)
    edit(manifest)
    with open(file, "w") as f:
        json.dump(manifest, f)


def _drop_param(path):
    file = os.path.join(path, PARAMS_FILE)
    with np.load(file) as data:
        kept = {k: data[k] for k in data.files if not k.endswith("mean/kernel")}
    np.savez(file, **kept)


def _truncate_params(path):
    file = os.path.join(path, PARAMS_FILE)
    with open(file, "r+b") as f:
        f.truncate(os.path.getsize(file) // 2)


def _flip_params_byte(path):
    """One byte of a stored array flipped: the zip's CRC-32 of that member no longer matches."""
    file = os.path.join(path, PARAMS_FILE)
    data = bytearray(open(file, "rb").read())
    data[200] ^= 0xFF
    open(file, "wb").write(bytes(data))


def _set(section, field, value):
    return lambda m: m["config"][section].__setitem__(field, value)


DAMAGE = {
    "missing directory": (lambda p: shutil.rmtree(p), "no exported policy"),
    "missing config.json": (lambda p: os.remove(os.path.join(p, CONFIG_FILE)), "config.json is missing"),
    "corrupt config.json": (lambda p: open(os.path.join(p, CONFIG_FILE), "w").write("{not json"), "not valid JSON"),
    "other format": (lambda p: _edit_manifest(p, lambda m: m.update(format="brax")), "not an efn_jax policy"),
    "format version": (lambda p: _edit_manifest(p, lambda m: m.update(format_version=99)), "format version 99"),
    "unknown config field": (lambda p: _edit_manifest(p, _set("network", "bogus", 1)), "config cannot be read"),
    "missing params": (lambda p: os.remove(os.path.join(p, PARAMS_FILE)), "actor_params.npz is missing"),
    "params missing a leaf": (_drop_param, r"missing \['params/mean/kernel'\]"),
    "truncated params": (_truncate_params, r"actor_params\.npz' is damaged \(File is not a zip file\); export it "
                         r"again from the run's last checkpoint: train\.py --resume"),
    "flipped params byte": (_flip_params_byte, r"actor_params\.npz' is damaged \(Bad CRC-32"),
    "params vs config shapes": (lambda p: _edit_manifest(p, _set("network", "width", 64)), "actor parameter"),
    "missing bank": (lambda p: shutil.rmtree(os.path.join(p, "bank")), "bank directory bank/ is missing"),
    "corrupt bank": (lambda p: os.remove(os.path.join(p, "bank", "steps.jsonl")), "bank .* cannot be loaded"),
    "bank vs config shapes": (lambda p: _edit_manifest(p, _set("shapes", "instruction_dim", 7)),
                              "bank instruction dim 384 does not match"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_load_rejects_bad_policy_directories(case, exported, tmp_path):
    damage, message = DAMAGE[case]
    path = str(tmp_path / "policy")
    shutil.copytree(exported, path)
    damage(path)
    with pytest.raises(CheckpointError, match=message) as info:
        load_policy(path)
    assert "\n" not in str(info.value)


def _damage_step(directory, step, what):
    """Damages checkpoint ``step`` the way a disk or an interrupted copy does."""
    root = os.path.join(directory, str(step), "default")
    data = [os.path.join(d, f) for d, _, files in os.walk(os.path.join(root, "ocdbt.process_0", "d")) for f in files]
    if what == "truncated data":
        for f in data:
            open(f, "r+b").truncate(4)
    elif what == "flipped byte":  # orbax reads it without complaint: the recorded checksums catch it
        for f in data:
            b = bytearray(open(f, "rb").read())
            b[len(b) // 2] ^= 0x10
            open(f, "wb").write(bytes(b))
    elif what == "truncated metadata":
        open(os.path.join(root, "_METADATA"), "r+b").truncate(10)
    else:
        shutil.rmtree(root)


@pytest.mark.parametrize("what", ["truncated data", "flipped byte", "truncated metadata", "missing item"])
def test_a_damaged_checkpoint_is_refused_in_one_line_naming_the_step_to_resume_from(tmp_path, what):
    state = lambda seed: {"x": jnp.arange(4096.0) * seed, "key": jax.random.key(seed)}  # arrays stored in d/
    save_checkpoint(tmp_path, 1, state(1))
    save_checkpoint(tmp_path, 2, state(2))
    _damage_step(str(tmp_path), 2, what)
    with pytest.raises(CheckpointError, match=r"checkpoint step 2 in .* is damaged \(.*\); remove .*2' to resume "
                                              "from step 1$") as info:
        restore_checkpoint(tmp_path, state(5))
    assert "\n" not in str(info.value)
    _assert_bitwise_equal(restore_checkpoint(tmp_path, state(5), step=1), state(1))


def test_replace_overwrites_a_step_and_checksums_follow_the_kept_steps(tmp_path):
    save_checkpoint(tmp_path, 1, _init_state(0))
    later = _run(_init_state(0), 1)
    save_checkpoint(tmp_path, 1, later, replace=True)  # a partial epoch's step, saved again when the epoch ends
    _assert_bitwise_equal(restore_checkpoint(tmp_path, _init_state(5)), later)
    for step in (2, 3, 4):
        save_checkpoint(tmp_path, step, later, keep=2)
    sums = json.loads((tmp_path / "checksums.json").read_text())["crc32"]
    assert sorted(sums) == ["3", "4"] == [str(s) for s in all_steps(tmp_path)]
    (tmp_path / "checksums.json").write_text("{torn")  # an unreadable record checks nothing and blocks nothing
    _assert_bitwise_equal(restore_checkpoint(tmp_path, _init_state(5)), later)
