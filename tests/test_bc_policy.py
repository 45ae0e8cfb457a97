"""The learned base policy (envs/bc_policy.py) behind the latent interface: its contract, a float64 reference of its
network, export -> load -> act on it, the base-mismatch errors and the shipped weights' manifest."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from efn_jax import config as config_lib
from efn_jax.learning import networks
from efn_jax.learning.act import make_act_fn
from efn_jax.memory import bank as bank_lib
from efn_jax.running import runs
from efn_jax.running.checkpoint import export_policy, load_policy
from envs import bc_policy, rollout
from references import ref_bc_forward
from scripts import load_script

E = 8  # envs (= the manifest's check episodes: one compiled rollout)
CFG = config_lib.smoke()


@pytest.fixture(scope="module")
def manifest():
    return bc_policy.load_manifest()


@pytest.fixture(scope="module")
def env(manifest):
    check = manifest["check"]
    return envs.make(check["suite"], base="bc")


@pytest.fixture(scope="module")
def runner(env):
    """The jitted rollout of the base policy alone, shared by the tests (one compile)."""
    return rollout.make_runner(env, chunk=10)


@pytest.fixture(scope="module")
def states(env, runner):
    reset, run = runner
    first = reset(jax.random.split(jax.random.key(3), E))
    later, _ = run(first, jax.random.key(4), 0)
    return first, later


@pytest.fixture(scope="module")
def fns(env):
    p = env.base_policy
    return dict(tokens=jax.jit(jax.vmap(p.tokens)), latent=jax.jit(jax.vmap(p.latent_action)),
                decode=jax.jit(p.decode), observe=jax.jit(jax.vmap(lambda s: bc_policy.observe(s.pipeline_state,
                                                                                                  s.info))))


def test_interface_shapes_dtypes_and_the_obs_are_its_tokens(env, states, fns):
    policy = env.base_policy
    s = policy.shapes
    assert (s.num_tokens, s.token_dim, s.action_tokens, s.action_dim, s.instruction_dim) == (16, 64, 4, 16, 384)
    assert env.observation_size == s.token_shape
    for state in states:
        tokens = fns["tokens"](state)
        latent = fns["latent"](state, jax.random.split(jax.random.key(0), E))
        control = fns["decode"](latent)
        assert tokens.shape == (E,) + s.token_shape and tokens.dtype == jnp.float32
        assert latent.shape == (E,) + s.action_shape and latent.dtype == jnp.float32
        assert control.shape == (E, s.action_tokens, 4) and bool(jnp.all(jnp.abs(control) <= 1.0))
        # what the pipeline reads is the network's features: the same function compiled into the env's program,
        # which XLA fuses its own way, so equal to float32 rounding rather than bit for bit
        np.testing.assert_allclose(tokens, state.obs, rtol=1e-5, atol=1e-5)
    instr = policy.instruction(jnp.int32(5))
    assert instr.shape == (384,) and abs(float(jnp.linalg.norm(instr)) - 1) < 1e-5


def test_tokens_latent_and_decode_are_deterministic_pure_functions(env, states, fns):
    policy = env.base_policy
    _, state = states
    tokens = fns["tokens"](state)
    np.testing.assert_array_equal(fns["tokens"](state), tokens)
    one = jax.tree.map(lambda x: x[1], state)
    np.testing.assert_allclose(policy.tokens(one), tokens[1], rtol=1e-5, atol=1e-5)  # eager, unbatched == vmapped
    l1 = fns["latent"](state, jax.random.split(jax.random.key(0), E))
    l2 = fns["latent"](state, jax.random.split(jax.random.key(1), E))
    np.testing.assert_array_equal(l1, l2)  # deterministic: the key is unused
    np.testing.assert_array_equal(fns["decode"](l1), fns["decode"](l1))
    assert not np.allclose(tokens[0], tokens[1])  # different scenes, different features


def test_network_matches_a_float64_reference(env, states, fns):
    policy = env.base_policy
    _, state = states
    entities = np.asarray(fns["observe"](state))
    tokens, latent = fns["tokens"](state), fns["latent"](state, jax.random.split(jax.random.key(0), E))
    slots = sum((bc_policy.ENTITY_SLOTS[k] for k in ("gripper", "objects", "regions", "fingers")), ())
    for i in range(E):
        instruction = np.asarray(policy.instruction(state.info["task_id"][i]))
        want_tokens, want_latent, want_control = ref_bc_forward(policy.params, entities[i], instruction, slots)
        np.testing.assert_allclose(tokens[i], want_tokens, atol=2e-4)
        np.testing.assert_allclose(latent[i], want_latent, atol=2e-4)
        np.testing.assert_allclose(fns["decode"](latent[i]), want_control, atol=2e-4)


def test_observe_reads_the_scene_through_the_camera(states, fns):
    from envs import scene

    _, state = states
    rows = np.asarray(fns["observe"](state))
    assert rows.shape == (E, 10, bc_policy.FEATURE_DIM)
    data = state.pipeline_state
    np.testing.assert_allclose(rows[:, 0, :3], np.asarray(data.qpos[:, :3]) * 10, rtol=1e-5)  # gripper, exact
    pos = np.asarray(jax.vmap(scene.object_pos)(data))
    np.testing.assert_allclose(rows[:, 1:5, :3], pos * 10, rtol=1e-5, atol=1e-6)  # no sites: no shift
    shifted = jax.tree.map(lambda x: x[0], state)
    shifted.info["view_shift"] = jnp.array([0.02, -0.01])
    moved = np.asarray(bc_policy.observe(shifted.pipeline_state, shifted.info))
    np.testing.assert_allclose(moved[1:5, :2] - rows[0, 1:5, :2], np.tile([0.2, -0.1], (4, 1)), atol=1e-5)
    np.testing.assert_allclose(moved[0], rows[0, 0], atol=1e-6)  # the gripper is seen where it is


def test_export_load_act_on_the_bc_base(env, states, fns, tmp_path):
    policy = env.base_policy
    first, later = states
    s = CFG.shapes
    bank = bank_lib.create(64, s.token_shape, s.action_shape, s.instruction_dim, 4, num_tasks=len(envs.tasks.TASKS))
    tokens = jnp.stack([fns["tokens"](first), fns["tokens"](later)], axis=1)  # two-step rollouts [E, 2, L, C]
    keys = jax.random.split(jax.random.key(0), E)
    latents = jnp.stack([fns["latent"](first, keys), fns["latent"](later, keys)], axis=1)
    instructions = jax.vmap(policy.instruction)(first.info["task_id"])
    bank = jax.jit(bank_lib.append_rollouts_info)(bank, tokens, latents, instructions, jnp.ones(E, bool),
                                                  first.info["task_id"], jnp.full(E, 2))[0]
    params = networks.init_actor(CFG, jax.random.key(1))
    loaded = load_policy(export_policy(tmp_path / "policy", params, CFG, bank))
    a0 = fns["latent"](later, keys)
    want, _ = make_act_fn(params, bank, CFG)(later.obs, a0, instructions, jax.random.key(2))
    got, info = loaded.act(later.obs, a0, instructions, jax.random.key(2))
    np.testing.assert_array_equal(got, want)
    assert bool(jnp.all(info.valid))
    control = fns["decode"](got)
    assert control.shape == (E, 4, 4) and bool(jnp.all(jnp.isfinite(control)))


def _run_dir(tmp_path, base):
    """A run directory whose config.json records ``base`` (None: not recorded, a scripted run)."""
    s = CFG.shapes
    bank = bank_lib.create(8, s.token_shape, s.action_shape, s.instruction_dim, 2, num_tasks=len(envs.tasks.TASKS))
    run = tmp_path / f"efn-{base}"
    export_policy(run / "policy", networks.init_actor(CFG, jax.random.key(0)), CFG, bank)
    saved = dict(suite="spatial", tasks=None, env_version=envs.ENV_VERSION, config=config_lib.to_dict(CFG))
    (run / "config.json").write_text(json.dumps(saved if base is None else dict(saved, base=base)))
    return str(run)


def test_a_run_on_one_base_refuses_the_other(tmp_path, capsys):
    bc_run, scripted_run = _run_dir(tmp_path, "bc"), _run_dir(tmp_path, None)
    assert runs.read_run(bc_run)["base"] == "bc" and runs.read_run(scripted_run)["base"] == "scripted"
    assert runs.check_base(runs.read_run(bc_run), "bc") is None and runs.check_base(runs.read_run(bc_run), None) is None
    why = runs.check_base(runs.read_run(scripted_run), "bc")
    assert "trained on the scripted base policy, not the bc one" in why and "\n" not in why
    loaded, why = runs.load_baseline(bc_run, "spatial", "efn", base="scripted")  # a baseline of the other base
    assert loaded is None and "trained on the bc base policy" in why
    assert load_script("eval_cli", "eval.py").main(["--checkpoint", bc_run, "--base", "scripted"]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and errors[0].startswith("eval.py: error:"), errors
    assert "trained on the bc base policy, not the scripted one" in errors[0]


def test_specs_and_banks_are_keyed_by_the_base():
    scripted, bc = envs.spec("spatial"), envs.spec("spatial", base="bc")
    assert "base" not in scripted.identity and bc.identity["base"] == "bc"
    from efn_jax.running import offline

    assert offline.bank_fingerprint(CFG, scripted) != offline.bank_fingerprint(CFG, bc)
    with pytest.raises(ValueError, match="unknown base policy 'vla'; valid: scripted, bc"):
        envs.spec("spatial", base="vla")
    with pytest.raises(ValueError, match="the BC base policy has token_dim=64"):
        envs.make("spatial", base="bc", token_dim=32)


def test_shipped_weights_load_and_reproduce_their_manifest(manifest, env, runner):
    assert manifest["format"] == "efn_jax.bc_policy" and manifest["env_version"] == envs.ENV_VERSION
    policy = env.base_policy
    assert sum(x.size for x in jax.tree.leaves(policy.params)) == manifest["parameters"]
    assert os.path.getsize(bc_policy.WEIGHTS_FILE) <= 10 * 2 ** 20
    check = manifest["check"]
    got = rollout.base_outcomes(env, check["episodes"], check["episodes"], check["seed"], runner=runner)
    assert got["success"] == check["success"] and got["steps"] == check["steps"]
    for suite, row in manifest["success"]["per_suite"].items():  # the manifest's table is self-consistent
        assert row["successes"] / row["episodes"] == pytest.approx(row["success"] / 100, abs=1e-4)


def test_train_bc_rejects_bad_counts(capsys):
    from envs import train_bc

    for bad in ("1,2", "0", "x"):
        with pytest.raises(SystemExit) as e:
            train_bc.main(["--demos_per_task", bad])
        assert e.value.code == 2
    assert "--demos_per_task must be one positive count or 4" in capsys.readouterr().err
    for flags, message in ((["--steps", "100"], "--steps must exceed the learning-rate warm-up's 200 steps, got 100"),
                           (["--workers", "-1"], "--workers must be 0 (one per core) or a positive count, got -1")):
        with pytest.raises(SystemExit) as e:
            train_bc.main(flags)
        assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.slow  # a demonstration collection's compile (in this process, then in two others) and 300 BC steps
def test_behaviour_cloning_fits_the_demonstrations_and_the_demo_file_replays_them(tmp_path):
    from envs import tasks, train_bc

    cfg = train_bc.BCTrainConfig(demos_per_task=(1, 1, 2, 1), collect_envs=16, steps=300, warmup=20)
    small = dataclasses.replace(cfg, demos_per_task=(1, 1, 1, 1))
    path = str(tmp_path / "demos.npz")
    data, stats, _ = train_bc.demonstrations(cfg, path)
    assert set(np.unique(data["task"])) == set(range(len(tasks.TASKS)))
    assert stats["goal"]["demos_per_task"] == 2 and np.all(data["demo"][np.isin(data["task"], tasks.task_ids("goal"))] < 2)
    again, _, _ = train_bc.demonstrations(small, path)  # the file's first ones: every task's first demonstration
    first = data["demo"] == 0
    for key in data:
        np.testing.assert_array_equal(again[key], data[key][first])
    with pytest.raises(ValueError, match="fewer demonstrations per task than asked on spatial"):
        train_bc.demonstrations(dataclasses.replace(cfg, demos_per_task=(3, 1, 1, 1)), path)
    side_by_side, side_stats = train_bc.collect_all(cfg, workers=2)  # the suites in two processes: the same episodes
    assert side_stats == stats
    for key in data:
        np.testing.assert_array_equal(side_by_side[key], data[key])
    params, curve = train_bc.train(data, cfg)
    assert curve[-1][1] < 0.3 * curve[0][1]  # the fit: MSE well below its value after the first 100 steps
