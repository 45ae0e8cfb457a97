"""Validation before any work (issue 42): every config value with a range is refused in one line that names its
field; train.py and eval.py print that line and exit 2 before they touch a device, an env or a checkpoint (flags
that mirror a config field take its type and choices); the offline bank's size is computed before it is allocated
and a bank that cannot fit is refused in one line. No env is built and nothing is compiled beyond a tiny jit: every
test here takes milliseconds."""
import dataclasses
import math
import re
import types

import jax
import jax.numpy as jnp
import pytest

from efn_jax import config as config_lib
from efn_jax.errors import UsageError
from efn_jax.memory import bank as bank_lib
from efn_jax.retrieval.retrieval import RetrievalConfig
from efn_jax.running import footprint
from scripts import load_script

nan, inf = math.nan, math.inf

BAD = [  # (section, field, value): each must be refused with a ValueError naming the field
    *(("shapes", f, 0) for f in ("num_tokens", "token_dim", "action_tokens", "action_dim", "instruction_dim")),
    ("shapes", "token_dim", None),
    ("network", "width", 0), ("network", "width", None), ("network", "num_heads", 0), ("network", "num_heads", 3),
    ("network", "actor_latents", 0), ("network", "critic_latents", 0), ("network", "encoder_layers", -1),
    ("network", "ffn_multiplier", 0), ("network", "head_hidden", 0), ("network", "dropout", 1.0),
    ("network", "dropout", -0.1), ("network", "residual_scale", -1.0), ("network", "residual_scale", 0.0),
    ("network", "residual_scale", nan), ("network", "residual_bound", -2.0), ("network", "residual_bound", 0.0),
    ("network", "residual_bound", "abc"), ("network", "residual_bound", None), ("network", "log_std_min", 5.0), ("network", "log_std_max", -inf),
    ("network", "mean_init_scale", -1.0), ("network", "init_log_std", inf), ("network", "dtype", "int8"),
    ("sac", "gamma", 1.5), ("sac", "gamma", -0.1), ("sac", "gamma", nan), ("sac", "tau", 0.0), ("sac", "tau", 1.5),
    ("sac", "actor_lr", 0.0), ("sac", "critic_lr", -1.0), ("sac", "alpha_lr", nan), ("sac", "init_alpha", 0.0),
    ("sac", "entropy_kappa", -1.0), ("sac", "batch_size", 0), ("sac", "updates_per_step", 0),
    ("sac", "replay_capacity", 10), ("sac", "actor_warmup", -1), ("sac", "target_std", 0.0),
    ("sac", "target_std", "x"), ("sac", "flat_optimizer", None),
    ("train", "num_envs", 0), ("train", "num_envs", None), ("train", "total_steps", 0),
    ("train", "steps_per_epoch", 0), ("train", "eval_episodes", -1), ("train", "log_every", 0),
    ("train", "checkpoint_every", 0), ("train", "bank_replicate_fraction", 0.0),
    ("train", "bank_replicate_fraction", 1.5), ("train", "seed", 1.5), ("train", "seed", None),
    ("train", "groups", 0), ("train", "bank_placement", "everywhere"),
    ("method", "success_bonus", nan), ("method", "proprio_tokens", (-1,)), ("method", "proprio_tokens", None),
    ("method", "deterministic", None), ("method", "learner", "dqn"),
    ("bank", "rollouts_per_task", 0), ("bank", "rollouts_per_task", None), ("bank", "grow_cap", 0),
    ("bank", "demo_levels", (-1,)), ("bank", "demo_levels", None), ("bank", "grow", None),
    ("bank", "admission", "best"),
    ("r2a", "neighbours", 0), ("r2a", "key_dim", 0), ("r2a", "hidden", 0), ("r2a", "hidden", None),
    ("gcttt", "top_m", 0), ("gcttt", "steps", -1), ("gcttt", "keep_percent", 0.0), ("gcttt", "keep_percent", 101.0),
    ("gcttt", "lr", 0.0), ("gcttt", "lr", inf), ("gcttt", "lam", -1.0), ("gcttt", "replay_rollouts_per_task", -1),
    ("gcttt", "top_m", None),
    ("retrieval", "k", 0), ("retrieval", "k", None), ("retrieval", "temperature", 0.0),
    ("retrieval", "temperature", inf), ("retrieval", "top_n_rollouts", 0), ("retrieval", "lam", 1.5),
    ("retrieval", "beta", -1.0), ("retrieval", "ref_length", -1.0), ("retrieval", "ref_length", "abc"),
    ("retrieval", "top_k_block", 0), ("retrieval", "use_efficiency_prior", None),
    *(("reward", f, -1.0) for f in ("w_abs", "w_prog", "w_mot", "w_lazy", "eps", "lam_time", "lam_res")),
    ("reward", "w_prog", nan), ("reward", "w_mot", inf), ("reward", "lam_time", None),
    ("reward_norm", "momentum", 0.0), ("reward_norm", "momentum", 1.5), ("reward_norm", "gain", 0.0),
    ("reward_norm", "gain", inf), ("reward_norm", "clip", 0.0), ("reward_norm", "enabled", None),
]


@pytest.mark.parametrize("section, field, value", BAD, ids=[f"{s}.{f}={v!r}" for s, f, v in BAD])
def test_bad_config_value_is_refused_in_one_line_naming_its_field(section, field, value):
    current = getattr(config_lib.default(), section)
    with pytest.raises(ValueError, match=field) as info:
        dataclasses.replace(current, **{field: value})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("section, field, value", [
    ("sac", "gamma", 0.0), ("sac", "gamma", 1.0), ("sac", "tau", 1.0), ("sac", "target_std", None),
    ("sac", "replay_capacity", 256), ("network", "dropout", 0.0), ("network", "encoder_layers", 0),
    ("network", "residual_scale", None), ("network", "mean_init_scale", 0.0), ("train", "eval_episodes", 0),
    ("train", "bank_replicate_fraction", 1.0), ("train", "seed", -3), ("retrieval", "lam", 0.0),
    ("retrieval", "ref_length", None), ("retrieval", "beta", 0.0), ("reward", "w_lazy", 0.0),
    ("reward_norm", "momentum", 1.0), ("gcttt", "steps", 0), ("gcttt", "replay_rollouts_per_task", 0),
    ("bank", "demo_levels", (0,))])
def test_edge_values_in_range_are_accepted(section, field, value):
    dataclasses.replace(getattr(config_lib.default(), section), **{field: value})


def test_every_preset_ablation_and_learner_builds_and_round_trips():
    for name in config_lib.PRESETS:
        cfg = config_lib.get_preset(name)
        assert config_lib.from_dict(config_lib.to_dict(cfg)) == cfg
        for ablation in config_lib.ABLATIONS:
            config_lib.ablate(cfg, ablation)
        for learner in config_lib.LEARNER_SETTINGS:
            config_lib.with_learner(cfg, learner)


def _saved_with_the_old_pair(config, control, scale) -> dict:
    """``config`` as a config.json written while the residual was two fields: ``residual_control`` (the bound in
    control units, or None: the latent scale as given) and ``residual_scale``."""
    data = config_lib.to_dict(config)
    network = {k: v for k, v in data["network"].items() if k not in ("residual_bound", "residual_scale")}
    return dict(data, network=dict(network, residual_control=control, residual_scale=scale))


def test_a_config_saved_with_the_old_residual_pair_reads_as_one_bound():
    """The scale that ran is kept beside the bound: the bound itself, or where there was none the latent scale at
    the suites' codec gain (at gain 1 under direct action); a file with the scale alone reads as one without a
    bound."""
    fast, direct = config_lib.fast(), config_lib.ablate(config_lib.fast(), "direct_action")
    for config, control, scale, bound in ((fast, 0.125, 0.17, 0.125), (fast, None, 0.5, 0.125),
                                          (direct, None, 4.5, 4.5), (fast, 1.0, 4.0, 1.0)):
        loaded = config_lib.from_dict(_saved_with_the_old_pair(config, control, scale))
        assert (loaded.network.residual_bound, loaded.network.residual_scale) == (bound, scale)
        assert loaded == config.replace(network=dict(residual_bound=bound, residual_scale=scale))
    alone = _saved_with_the_old_pair(fast, None, 0.5)
    del alone["network"]["residual_control"]
    assert config_lib.from_dict(alone) == config_lib.from_dict(_saved_with_the_old_pair(fast, None, 0.5))


def test_a_derived_residual_scale_belongs_to_its_bound():
    """A new bound, or direct action switched, drops the scale derived from the old one unless it is given."""
    derived = config_lib.fast().replace(network=dict(residual_scale=0.17))
    assert derived.replace(sac=dict(batch_size=64)).network.residual_scale == 0.17
    assert derived.replace(network=dict(residual_bound=0.2)).network.residual_scale is None
    assert config_lib.ablate(derived, "direct_action").network.residual_scale is None
    assert derived.replace(network=dict(residual_bound=0.2, residual_scale=0.3)).network.residual_scale == 0.3


def test_override_refuses_a_bad_value_naming_it():
    with pytest.raises(ValueError, match=r"network\.residual_bound must be finite and > 0, got -1\.0"):
        config_lib.override(config_lib.default(), ["network.residual_bound=-1"])
    with pytest.raises(UsageError, match=r"^network\.residual_scale is derived from network\.residual_bound .*; set "
                                         r"network\.residual_bound instead$"):
        config_lib.override(config_lib.default(), ["network.residual_scale=0.2"])
    with pytest.raises(ValueError, match=r"train\.num_envs must be a number, got None"):
        config_lib.override(config_lib.default(), ["train.num_envs=none"])
    with pytest.raises(ValueError, match=r"^sac\.batch_size takes an integer, got 'abc'$"):
        config_lib.override(config_lib.default(), ["sac.batch_size=abc"])
    with pytest.raises(ValueError, match=r"^sac\.actor_lr takes a number, got '1e-3x'$"):
        config_lib.override(config_lib.default(), ["sac.actor_lr=1e-3x"])


def test_a_config_holds_static_values_only():
    """A traced value (retrieve_sharded's global L-bar) is an argument of the function that reads it, never a field
    of a frozen config: one is refused, in one line naming the field."""
    def build(x):
        with pytest.raises(ValueError, match="retrieval.ref_length must be none or a number > 0") as info:
            dataclasses.replace(RetrievalConfig(), ref_length=x)
        assert "\n" not in str(info.value)
        return x

    jax.jit(build)(3.0)
    assert hash(config_lib.default()) == hash(config_lib.default())  # hashable: a static argument of jax.jit


LEARNER_INPUTS = {  # learner: (retrieval, row_slots, state, prev_frame, bank_memory), what the networks read
    "efn": (True, True, False, False, False), "resact": (False, True, False, True, False),
    "r2a": (False, False, True, False, True), "gcttt": (False, False, True, False, False)}


@pytest.mark.parametrize("learner", config_lib.LEARNERS)
def test_each_learner_declares_its_inputs(learner):
    method = config_lib.with_learner(config_lib.default(), learner).method
    inputs = config_lib.MethodConfig(learner=learner).inputs
    got = (inputs.retrieval, inputs.row_slots, inputs.state, inputs.prev_frame, inputs.bank_memory)
    assert got == LEARNER_INPUTS[learner] and inputs.reads and method.use_retrieval == inputs.retrieval
    assert method.inputs.state == (learner != "efn")  # train.py's ResAct reads l and f_prop (state_inputs)


def _refused(main, argv, prog: str, capsys) -> str:
    """The one line ``main(argv)`` refuses ``argv`` with (status 2, nothing on stdout)."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse exits itself
        code = e.code
    captured = capsys.readouterr()
    assert code == 2, captured
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), captured.err
    assert captured.out == "", captured.out
    return lines[0]


@pytest.mark.parametrize("argv, said", [
    (["--set", "network.residual_bound=-1"], "network.residual_bound must be finite and > 0, got -1.0"),
    (["--set", "network.residual_scale=0.2"], "network.residual_scale is derived from network.residual_bound"),
    (["--set", "sac.gamma=1.5"], "sac.gamma must be in [0, 1], got 1.5"),
    (["--set", "network.width=0"], "network.width must be >= 1, got 0"),
    (["--set", "sac.replay_capacity=10"], "sac.replay_capacity must be at least sac.batch_size (256), got 10"),
    (["--set", "retrieval.temperature=0"], "positive temperature"),
    (["--preset", "nope"], "argument --preset: invalid choice: 'nope'"),  # argparse's own error, one line too
    (["--num_envs", "0"], "train.num_envs must be >= 1, got 0"),  # the config's own check of its field
    (["--num_envs", "many"], "argument --num_envs: invalid int value: 'many'"),
    (["--admission", "best"], "argument --admission: invalid choice: 'best'"),  # the config's choices
    (["--bank_placement", "everywhere"], "argument --bank_placement: invalid choice: 'everywhere'"),
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--max_minutes", "-1"], "--max_minutes must be a positive finite number of minutes, got -1.0"),
    (["--max_minutes", "nan"], "--max_minutes must be a positive finite number of minutes, got nan"),
    (["--max_minutes", "inf"], "--max_minutes must be a positive finite number of minutes, got inf"),
    (["--max_minutes", "0"], "--max_minutes must be a positive finite number of minutes, got 0.0"),
    (["--chunk_steps", "0"], "--chunk_steps must be positive, got 0"),
    (["--horizon", "-3"], "--horizon must be positive, got -3"),
    (["--num_processes", "0"], "--num_processes must be positive, got 0"),
    (["--process_id", "-1"], "--process_id must be >= 0, got -1"),
    (["--seed", "-1"], "--seed must be in [0, 2147483648), got -1"),
    (["--seed", "4294967301"], "--seed must be in [0, 2147483648), got 4294967301")])
def test_train_cli_refuses_bad_flags_in_one_line(argv, said, tmp_path, capsys):
    cli = load_script("train_cli", "train.py")
    assert said in _refused(cli.main, [*argv, "--run_dir", str(tmp_path / "run")], "train.py", capsys)
    assert not (tmp_path / "run").exists()  # refused before anything was set up


def test_train_flags_that_mirror_a_config_field_set_it():
    cli = load_script("train_cli", "train.py")
    given = dict(num_envs="16", total_steps="160", steps_per_epoch="5", seed="3", log_every="2", checkpoint_every="4",
                 eval_episodes="0", bank_placement="sharded", reward="env", admission="success")
    args = cli.parse_args([*(x for flag, value in given.items() for x in (f"--{flag}", value)), "--groups", "2"])
    paths = {flag: path for items in cli.CONFIG_FLAGS.values() for flag, path, _, _ in items}
    assert set(paths) == set(given) | {"groups"}
    cfg = cli.build_config(args, groups=2)
    want = config_lib.override(config_lib.default(), [f"{paths[f]}={v}" for f, v in given.items()] + ["train.groups=2"])
    assert cfg == want
    unset = cli.build_config(cli.parse_args(["--preset", "smoke"]))  # unset flags leave the preset's values
    assert unset == config_lib.smoke()


@pytest.mark.parametrize("argv, said", [
    (["--jobs", "0"], "--jobs must be positive, got 0"),
    (["--retrieval_temperature", "nan"], "retrieval_temperature must be finite and >= 0, got nan"),
    (["--retrieval_temperature", "inf"], "retrieval_temperature must be finite and >= 0, got inf"),
    (["--similarity_threshold", "5"], "similarity_threshold must be in [0, 1]"),
    (["--similarity_threshold", "-0.5"], "similarity_threshold must be in [0, 1]"),
    (["--episodes_per_task", "-5"], "episodes_per_task must be positive, got -5"),
    (["--site_count", "0", "--sites", "train"], "--site_count must be positive, got 0"),
    (["--warmup_waves", "-1"], "warmup_waves must be >= 0, got -1"),
    (["--seed", "4294967296"], "seed must be in [0, 2147483648)"),
    (["--wave_envs", "many"], "argument --wave_envs: invalid int value: 'many'"),
    (["--admit", "some"], "argument --admit: invalid choice: 'some'")])
def test_eval_cli_refuses_bad_flags_in_one_line_naming_the_field(argv, said, tmp_path, capsys):
    """Refused before any env is imported or checkpoint read (the checkpoint named here does not exist)."""
    cli = load_script("eval_cli", "eval.py")
    argv = ["--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "out"), *argv]
    assert said in _refused(cli.main, argv, "eval.py", capsys)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("capacity, max_rollouts, token_shape, action_shape, instruction_dim, token_dtype, tasks", [
    (12, 3, (4, 8), (2, 3), 5, jnp.float32, 1), (110 * 7, 7, (16, 64), (4, 16), 384, jnp.float32, 16),
    (20, 4, (3, 5), (1, 2), 7, jnp.bfloat16, 3)])
def test_estimate_bytes_is_exactly_what_create_allocates(capacity, max_rollouts, token_shape, action_shape,
                                                          instruction_dim, token_dtype, tasks):
    bank = bank_lib.create(capacity, token_shape, action_shape, instruction_dim, max_rollouts, num_tasks=tasks,
                           token_dtype=token_dtype)
    real = sum(x.nbytes for x in jax.tree.leaves(bank))
    assert bank_lib.estimate_bytes(capacity, token_shape, action_shape, instruction_dim, max_rollouts, token_dtype,
                                   num_tasks=tasks) == real


def fake_spec(tasks=3, sites=2, horizon=10):
    """What ``footprint.offline_bank_bytes`` reads of an EnvSpec (no env is built)."""
    return types.SimpleNamespace(task_ids=tuple(range(tasks)), num_task_ids=tasks, num_sites=sites, first_site=0,
                                 horizon=horizon)


def test_offline_bank_estimate_is_the_bank_collect_offline_bank_creates():
    cfg, spec = config_lib.smoke(), fake_spec()
    n = cfg.bank.rollouts_per_task * len(spec.task_ids) * spec.num_sites  # as collect_offline_bank sizes it
    s = cfg.shapes
    bank = bank_lib.create(n * spec.horizon, s.token_shape, s.action_shape, s.instruction_dim, n,
                           num_tasks=spec.num_task_ids)
    need = footprint.offline_bank_bytes(cfg, spec)
    assert need["bank"] == sum(x.nbytes for x in jax.tree.leaves(bank)) and need["rows"] == n * spec.horizon
    per_step = 4 * (s.num_tokens * s.token_dim + 2 * s.action_tokens * s.action_dim)  # [n, T, L, C] frames, a0, a
    assert need["recorded"] == n * spec.horizon * per_step
    assert need["peak"] == need["recorded"] + 2 * need["bank"]


def test_a_bank_that_cannot_fit_is_refused_in_one_line_with_its_size():
    cfg, spec = config_lib.smoke(), fake_spec()
    need = footprint.offline_bank_bytes(cfg, spec)
    footprint.check_bank_fits(cfg, spec, available=need["peak"])  # fits exactly
    with pytest.raises(UsageError) as info:
        footprint.check_bank_fits(cfg, spec, available=1000)
    message = str(info.value)
    assert "\n" not in message and f"{need['bank'] / 1e6:.1f} MB bank" in message and "0.0 MB of memory" in message
    assert "fewer than 1 rollout per task" in message


def test_the_issue_case_is_refused_with_a_count_that_fits():
    """train.py --sites train --suite all --num_envs 3 on a 24 GB machine: 64 rollouts per task x 16 tasks x 64
    sites of 110 steps, whose 29.5 GB of recorded frames used to fail to allocate after minutes of work."""
    cfg, spec = config_lib.default().replace(train=dict(num_envs=3)), fake_spec(tasks=16, sites=64, horizon=110)
    need = footprint.offline_bank_bytes(cfg, spec)
    assert need["rows"] == 7_208_960 and need["rows"] * 16 * 64 * 4 == 29_527_900_160  # the tokens: 29.5 GB
    with pytest.raises(UsageError, match=r"35\.3 GB bank \(7,208,960 rows\) and need 103\.7 GB at once.* 24\.0 GB"
                                         r" of memory is available; shrink it with --set bank\.rollouts_per_task="
                                         r"(\d+) \(now 64\)") as info:
        footprint.check_bank_fits(cfg, spec, available=24 * 10**9)
    fits = int(re.search(r"rollouts_per_task=(\d+)", str(info.value)).group(1))
    assert fits >= 1
    footprint.check_bank_fits(cfg.replace(bank=dict(rollouts_per_task=fits)), spec, available=24 * 10**9)


def test_a_demonstration_bank_that_cannot_fit_is_refused():
    cfg, spec = config_lib.sites(), fake_spec(tasks=4, sites=12, horizon=20)
    need = footprint.offline_bank_bytes(cfg, spec)
    levels = config_lib.sites().bank.demo_levels
    assert need["rollouts"] == 4 * sum(levels[i % len(levels)] for i in range(12))  # 12 sites cycle through the levels
    with pytest.raises(UsageError, match=r"site demonstrations .*--site_demos"):
        footprint.check_bank_fits(cfg, spec, available=need["peak"] - 1)


def test_available_memory_is_known_on_this_device():
    available, where = footprint.available_memory()
    assert available is None or available > 0, (available, where)


def test_command_buffers_join_xla_flags_once():
    from efn_jax.running.cli import COMMAND_BUFFER_FLAG, with_command_buffers

    assert with_command_buffers(None) == COMMAND_BUFFER_FLAG
    assert with_command_buffers("--xla_dump_to=/tmp/x") == f"--xla_dump_to=/tmp/x {COMMAND_BUFFER_FLAG}"
    assert with_command_buffers(with_command_buffers("")) == COMMAND_BUFFER_FLAG  # never twice
    mine = "--xla_gpu_enable_command_buffer=FUSION"
    assert with_command_buffers(mine) == mine  # the user's own choice of command buffers stands
