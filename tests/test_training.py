"""The vectorized residual-SAC loop, the training pipeline (efn_jax.running.experiment) and train.py, on the real MJX
suite with the smoke preset.

Episodes are cut at ``HORIZON`` decisions (``envs.spec(..., horizon=...)``): every MJX rollout costs its length in
CPU time. The module fixture compiles the offline bank's collection and the training epoch once; the in-process
``experiment.train`` run builds the same programs and finds them in the persistent compilation cache
(tests/conftest.py). train.py itself runs as a user runs it, in subprocesses: its flags and one-line errors here,
interruption and resume end to end under ``-m slow``.
"""
import json
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from scripts import load_script
from efn_jax import config as config_lib
from efn_jax.errors import UsageError
from efn_jax.learning import controllers
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import context
from efn_jax.learning.reward import RunningNorm
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.collect import run_episodes
from efn_jax.running import experiment, footprint, offline, rundir
from efn_jax.running.trainer import Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFG = config_lib.smoke()
SUITE = "spatial"
HORIZON = 25  # spatial's successful base episodes take ~23 decisions on average
E = CFG.train.num_envs


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    # the same builders (and so the same compiled programs, via JAX's persistent cache) as experiment.train's
    bank_dir = str(tmp_path_factory.mktemp("bank") / "bank")  # the training runs below reuse this offline bank
    spec = envs.spec(SUITE, horizon=HORIZON)
    bank, _ = experiment.offline_bank(CFG, spec, bank_dir)
    trainer = Trainer(CFG, spec.make_env(E), spec.policy)
    init = jax.jit(trainer.init)
    carry = init(jax.random.key(1), bank)
    # one trace serves the compiled epoch (it donates its carry: pass copies of states a test reads again) and the
    # tests that read the program
    traced = experiment.jit_epoch(trainer).trace(copy(carry), bank, CFG.train.steps_per_epoch)
    epoch = traced.lower().compile()
    after, metrics = epoch(copy(carry), bank)
    return dict(trainer=trainer, spec=spec, bank=bank, bank_dir=bank_dir, init=init, epoch=epoch,
                jaxpr=traced.jaxpr.jaxpr,
                before=carry, after=after, metrics=metrics, horizon=spec.horizon)


def copy(tree):
    return jax.tree.map(jnp.copy, tree)


@pytest.mark.slow  # two more compiles (~60 s on CI); train.py's end-to-end tests run the switched program
def test_one_compiled_evaluation_switches_between_efn_and_the_base_policy(setup):
    """The final evaluation runs EFN and the base policy through one program (controllers.switch on a traced
    index). Its EFN episodes must be exactly those of the EFN-only program, and its base run starts from the same
    reset keys."""
    trainer, bank, horizon = setup["trainer"], setup["bank"], setup["horizon"]
    params, rng, policy = setup["after"].train.actor_params, jax.random.key(3), trainer.policy
    run = lambda control, memory: run_episodes(trainer.env, policy, control, memory, E, horizon, rng, record=False)
    efn = controllers.efn(policy, CFG, params, bank)
    switched = jax.jit(lambda i: run(controllers.switch([controllers.base(), efn], i), (None, None)))
    own = jax.jit(lambda: run(efn, None))()
    got, base = switched(jnp.int32(1)), switched(jnp.int32(0))
    for field in ("success", "steps", "finished", "task_id"):
        np.testing.assert_array_equal(np.asarray(getattr(got, field)), np.asarray(getattr(own, field)))
    np.testing.assert_array_equal(np.asarray(base.task_id), np.asarray(own.task_id))


def test_offline_bank_holds_the_base_rollouts(setup):
    bank = setup["bank"]
    n = CFG.bank.rollouts_per_task * len(envs.list_tasks(SUITE))
    assert int(bank_lib.num_rollouts(bank)) == n  # admission "all": every finished rollout
    lengths = np.asarray(bank.rollout_length)[np.asarray(bank.rollout_valid)]
    assert int(bank_lib.num_rows(bank)) == lengths.sum() and np.all(lengths <= setup["horizon"])
    succ = np.asarray(bank.successor)
    rows = np.flatnonzero(succ >= 0)
    np.testing.assert_array_equal(np.asarray(bank.step_idx)[succ[rows]], np.asarray(bank.step_idx)[rows] + 1)


def test_epoch_runs_and_changes_parameters(setup):
    before, after, m = setup["before"], setup["after"], setup["metrics"]
    assert int(after.train.env_steps) == CFG.train.steps_per_epoch * E
    # updates start once one batch (32) is stored before the actor step: 8 envs have stored 32 by the 5th step
    assert int(after.train.grad_steps) == 1 * CFG.sac.updates_per_step
    leaves = lambda t: jax.tree.leaves(t)
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(before.train.actor_params),
                                                        leaves(after.train.actor_params)))
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(before.train.critic_params),
                                                        leaves(after.train.critic_params)))
    for k, v in m.items():
        assert np.isfinite(float(v)), k
    assert 0.0 <= float(m["s_next"]) <= 1.0 and 0.0 <= float(m["retrieval_valid"]) <= 1.0


def _equations(jaxpr):
    """Every equation of a jaxpr and of the jaxprs nested in its equations' parameters."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    yield from _equations(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    yield from _equations(sub)


def _scopes(equations):
    """The named scopes (jax.named_scope parts) that the equations were traced under."""
    return {part for e in equations for part in str(e.source_info.name_stack).split("/")}


def test_gradient_steps_are_gated_by_a_select_not_a_cond(setup):
    """The gate "the replay holds a batch" selects the gradient steps' results: no ``cond`` of the epoch holds
    them (on GPU a cond copies its predicate to the host and waits, once per actor step). The gate itself is
    checked by test_epoch_runs_and_changes_parameters (exactly one actor step's gradient steps are kept)."""
    jaxpr = setup["jaxpr"]
    conds = [e for e in _equations(jaxpr) if e.primitive.name == "cond"]
    for branch in (b for e in conds for b in e.params["branches"]):
        assert not _scopes(_equations(branch.jaxpr)) & {"replay_sample", "critic_update", "actor_update"}
    assert {"replay_sample", "critic_update", "actor_update"} <= _scopes(_equations(jaxpr))


def test_replay_stores_rows_and_reconstructs_retrieved_tokens(setup):
    trainer, bank, after = setup["trainer"], setup["bank"], setup["after"]
    size = int(trainer.replay_buffer.size(after.replay))
    assert size == CFG.train.steps_per_epoch * E
    _, batch = trainer.replay_buffer.sample(after.replay)
    rows = np.asarray(batch.row)
    np.testing.assert_array_equal(rows, np.round(rows))  # exact integers in the float replay
    assert np.all((rows >= 0) & (rows < bank.capacity))
    ctx = context(CFG, bank, batch.tokens, batch.base_action, batch.row, batch.prev_tokens, batch.prev_action)
    np.testing.assert_array_equal(np.asarray(ctx.ret_tokens), np.asarray(bank.tokens)[rows.astype(int)])
    np.testing.assert_array_equal(np.asarray(ctx.ret_action), np.asarray(bank.actions)[rows.astype(int)])


@pytest.mark.slow  # the ResAct epoch's own compile (~16 s); tests/test_baselines.py trains ResAct end to end
def test_only_the_resact_replay_stores_the_previous_frame(setup):
    """EFN's replay rows hold no F_{t-1} (only the ResAct-style inputs read it); ResAct's hold all of it, R2A's the
    episode's site (its u_t keeps to the site's rows) and GC-TTT's neither. The baselines' epochs on the real suite are
    traced, not compiled: each insert must accept the rows its actor step builds, and each sampled batch must build
    its learner's contexts (R2A's retrieval context over the bank, GC-TTT's state and goal)."""
    trainer, bank = setup["trainer"], setup["bank"]
    width = lambda t: t.replay_buffer._data_shape[1]
    extra = dict(resact=CFG.shapes.num_tokens * CFG.shapes.token_dim, r2a=1, gcttt=0)
    for name, cfg in (("resact", CFG.replace(method=dict(learner="resact", reward_source="env"))),
                      ("r2a", config_lib.with_learner(CFG, "r2a")), ("gcttt", config_lib.with_learner(CFG, "gcttt"))):
        t = Trainer(cfg, trainer.env, trainer.policy)
        assert width(t) - width(trainer) == extra[name], name
        carry = jax.eval_shape(t.init, jax.random.key(0), bank)
        after, metrics = jax.eval_shape(lambda c, b: t.epoch(c, b, 1), carry, bank)
        assert after.replay.data.shape == (CFG.sac.replay_capacity, width(t))
        assert {"critic_loss", "actor_loss", "success_rate"} <= set(metrics)
        _, batch = jax.eval_shape(t.replay_buffer.sample, after.replay)
        frames = CFG.shapes.token_shape if name == "resact" else (CFG.shapes.num_tokens, 0)
        assert batch.prev_tokens.shape == (CFG.sac.batch_size, *frames)
        assert (batch.site is not None) == (name == "r2a")


def test_resume_from_checkpoint_equals_uninterrupted(setup, tmp_path):
    from efn_jax.running import checkpoint

    bank, epoch = setup["bank"], setup["epoch"]
    straight, straight_metrics = epoch(copy(setup["after"]), bank)
    checkpoint.save_checkpoint(str(tmp_path / "ckpt"), 1, setup["after"])
    template = setup["init"](jax.random.key(99), bank)  # a different state of the same structure
    restored = checkpoint.restore_checkpoint(str(tmp_path / "ckpt"), template)
    resumed, resumed_metrics = epoch(restored, bank)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in straight_metrics:
        np.testing.assert_array_equal(np.asarray(straight_metrics[k]), np.asarray(resumed_metrics[k]))


# ----------------------------------------------------------------------------- the pipeline in process
def read_metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def train_in_process(setup, run_dir, **train):
    """experiment.train as train.py calls it, on the fixture's offline bank; (result, its log lines)."""
    cfg, logged = CFG.replace(train=train), []
    result = experiment.train(cfg, setup["spec"], str(run_dir), bank_dir=setup["bank_dir"], command="python x",
                              log=logged.append)
    return cfg, result, logged


def check_run_dir(run, cfg, result, logged):
    """What experiment.train leaves in its run directory: config, metrics per epoch, TensorBoard, checkpoints,
    eval.json with the command, device and wall times, and an export that loads and acts."""
    epochs = cfg.train.total_steps // (cfg.train.num_envs * cfg.train.steps_per_epoch)
    assert result.status == "done" and result.epoch == epochs and result.env_steps == cfg.train.total_steps
    assert any(line.startswith("bank: reusing") for line in logged)
    assert [m["epoch"] for m in read_metrics(run)] == list(range(1, epochs + 1))
    assert (run / "tb").is_dir() and any((run / "tb").iterdir())
    from efn_jax import load_policy
    from efn_jax.running import checkpoint

    assert checkpoint.latest_step(str(run / "checkpoints")) == epochs
    saved = json.loads((run / "config.json").read_text())
    trained = config_lib.from_dict(saved["config"])  # with the residual's latent scale the run derived
    assert trained == cfg.replace(network=dict(residual_scale=trained.network.residual_scale))
    assert saved["suite"] == SUITE
    assert trained.network.residual_scale == pytest.approx(residual_lib.scale(cfg), rel=1e-5)  # the scripted codec
    assert saved["env_version"] == envs.ENV_VERSION and saved["overrides"] == dict(horizon=HORIZON)
    ev = json.loads((run / "eval.json").read_text())
    assert ev["command"] == saved["command"] == "python x" and ev["device"] == saved["device"] == "cpu"
    assert ev["env_steps"] == cfg.train.total_steps and ev["wall"]["train_s"] > 0
    policy = load_policy(result.policy_dir)
    s = policy.config.shapes
    out, info = policy.act(jnp.zeros(s.token_shape), jnp.zeros(s.action_shape), jnp.ones(s.instruction_dim),
                           jax.random.key(0))
    assert out.shape == s.action_shape and np.all(np.isfinite(np.asarray(out)))
    return ev


def test_train_writes_its_run_directory_and_exports(setup, tmp_path, monkeypatch):
    """With the final evaluation skipped (eval_episodes 0), as the default suite runs it: config.json written once,
    the bank's plan computed once. The finished run then refuses a fresh start and keeps every file; a bank that
    cannot be used is refused before anything is written."""
    writes, plans = [], []
    write_json, plan_bank = rundir.write_json, experiment.plan_bank
    monkeypatch.setattr(rundir, "write_json", lambda path, data: writes.append(path) or write_json(path, data))
    for module in (experiment, offline, footprint):
        monkeypatch.setattr(module, "plan_bank", lambda config, spec: plans.append(1) or plan_bank(config, spec))
    cfg, result, logged = train_in_process(setup, tmp_path / "run", eval_episodes=0)
    assert writes == [str(tmp_path / "run" / "config.json")] and len(plans) == 1
    ev = check_run_dir(tmp_path / "run", cfg, result, logged)
    assert ev["skipped"] == "eval_episodes 0" and "efn" not in ev and "base" not in ev and result.eval == ev
    assert any(line.startswith("run: ") for line in logged[:2])  # where it writes, first
    files = {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()}
    with pytest.raises(UsageError, match="holds a finished run"):
        experiment.train(cfg.replace(sac=dict(batch_size=64)), setup["spec"], str(tmp_path / "run"),
                         bank_dir=setup["bank_dir"])
    assert {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()} == files
    with pytest.raises(UsageError, match="collected with other seed"):
        experiment.train(cfg.replace(train=dict(seed=5)), setup["spec"], str(tmp_path / "new"),
                         bank_dir=setup["bank_dir"])
    assert not (tmp_path / "new").exists()


@pytest.mark.slow  # the final evaluation's rollout (EFN and the base policy in one program) compiles in ~30 s
def test_train_evaluates_efn_against_the_base_policy(setup, tmp_path):
    cfg, result, logged = train_in_process(setup, tmp_path / "run", eval_episodes=4)
    ev = check_run_dir(tmp_path / "run", cfg, result, logged)
    assert ev == result.eval and ev["efn"]["episodes"] == ev["base"]["episodes"] == 4
    assert isinstance(ev["efn_beats_base"], bool) and 0 <= ev["efn"]["success"] <= 100
    w = ev["wall"]
    assert all(w[k] >= 0 for k in ("bank_s", "train_s", "eval_s")) and w["total_s"] >= w["train_s"] + w["eval_s"]


# ----------------------------------------------------------------------------- train.py as a user runs it
def run_train(*args, timeout=600):
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--preset", "smoke", *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def interrupted_then_resumed(tmp_path_factory):
    """train.py stopped by Ctrl-C after its first epoch, then resumed to one epoch more, as a user would (the first
    run collects the offline bank of the full-horizon suite, the second finds and reuses it)."""
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    bank_dir = run_dir.parent / "bank"
    per_epoch = CFG.train.steps_per_epoch * E
    args = ["--preset", "smoke", "--suite", SUITE, "--run_dir", str(run_dir), "--bank_dir", str(bank_dir),
            "--checkpoint_every", "10000", "--eval_episodes", "4"]
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "train.py"), *args, "--total_steps",
                             str(10_000 * per_epoch)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    metrics = run_dir / "metrics.jsonl"
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None and not (metrics.exists() and metrics.read_text()):
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, interrupt_err = proc.communicate(timeout=600)
    stopped_at = len(read_metrics(run_dir))
    from efn_jax.running import checkpoint

    latest = checkpoint.latest_step(str(run_dir / "checkpoints"))
    resumed = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), *args, "--resume", "--total_steps",
                              str((stopped_at + 1) * per_epoch)], cwd=ROOT, capture_output=True, text=True,
                             timeout=900)
    return dict(run_dir=run_dir, code=proc.returncode, err=interrupt_err, stopped_at=stopped_at, latest=latest,
                resumed=resumed)


@pytest.mark.slow  # two train.py processes, each compiling the full-horizon programs (~3 min on a 2-core CPU)
def test_sigint_saves_a_loadable_checkpoint_and_resume_continues(interrupted_then_resumed):
    r = interrupted_then_resumed
    assert r["code"] == 130, r["err"][-2000:]
    assert "checkpoint" in r["err"] and r["latest"] == r["stopped_at"] >= 1
    assert r["resumed"].returncode == 0, r["resumed"].stderr[-3000:]
    assert f"resumed from epoch {r['stopped_at']}" in r["resumed"].stdout
    run = r["run_dir"]
    assert [m["epoch"] for m in read_metrics(run)] == list(range(1, r["stopped_at"] + 2))
    ev = json.loads((run / "eval.json").read_text())
    assert ev["efn"]["episodes"] == ev["base"]["episodes"] == 4
    assert "--resume" in ev["command"] and ev["command"].startswith("python train.py ")
    assert "device: cpu" in r["resumed"].stdout and "exported policy" in r["resumed"].stdout
    assert "eval    efn: success" in r["resumed"].stdout and "bank: reusing" in r["resumed"].stdout


def test_bad_input_gives_one_line_errors(setup, tmp_path, capsys):
    """What a user can get wrong is refused before any work, in one line: train.py prints it without a traceback
    and exits 2 (checked on an argparse error and a bad env name); the library raises UsageError for the rest."""
    cli = load_script("train_cli", "train.py")
    for args, said in ((["--eval_episodes", "-1"], "train.eval_episodes must be >= 0"),
                       (["--suite", "nonexistent", "--physics", "mujoco"], "argument --suite: invalid choice")):
        try:
            code = cli.main([*args, "--run_dir", str(tmp_path / "x")])
        except SystemExit as e:  # argparse's own exit
            code = e.code
        err = capsys.readouterr().err
        assert code == 2 and said in err and "Traceback" not in err, err[-2000:]
        assert len([line for line in err.splitlines() if "error" in line]) == 1, err
    spec = setup["spec"]
    with pytest.raises(ValueError, match="unknown MJX backend 'mujoco'"):
        envs.spec(SUITE, physics="mujoco")
    with pytest.raises(UsageError, match="not writable"):
        rundir.check_writable("/proc/forbidden")
    with pytest.raises(UsageError, match="nothing to resume"):
        experiment.train(CFG, spec, str(tmp_path / "y"), resume=True)
    old_run = tmp_path / "old"  # a run saved on other envs (config.json with an older env_version)
    old_run.mkdir()
    (old_run / "config.json").write_text(json.dumps(dict(spec.identity, env_version=envs.ENV_VERSION - 1,
                                                         config=config_lib.to_dict(CFG))))
    with pytest.raises(UsageError, match=f"'env_version': {envs.ENV_VERSION - 1}"):
        experiment.train(CFG, spec, str(old_run), resume=True)
    (old_run / "config.json").write_text(json.dumps(dict(spec.identity, config=config_lib.to_dict(
        CFG.replace(sac=dict(tau=0.5))))))
    with pytest.raises(UsageError, match="config differs"):
        experiment.train(CFG, spec, str(old_run), resume=True)
    with pytest.raises(ValueError, match="unknown preset"):
        config_lib.get_preset("huge")
    # the paper's shapes are not the shipped suites': refused before any bank is built or allocated
    with pytest.raises(UsageError, match=r"config 'paper' was built for tokens \(256, 4096\).*gives \(16, 64\)"):
        experiment.offline_bank(config_lib.paper(), spec, str(tmp_path / "pb"))
    assert not (tmp_path / "pb").exists()


def test_train_py_maps_every_ablation_flag_to_its_config_field():
    """--print_config shows what the flags built: each --ablation sets its fields (config.ABLATIONS) and nothing
    else, an explicit --reward wins over --no_retrieval's env reward, and --set is applied last."""
    ablations = [x for name in ("no_sac", "direct_action", "no_anti_idle", "no_instruction", "no_efficiency")
                 for x in ("--ablation", name)]
    out = run_train("--print_config", "--no_retrieval", "--reward", "dense", *ablations, "--admission", "success",
                    "--seed", "4", "--total_steps", "80", "--set", "method.success_bonus=2")
    assert out.returncode == 0, out.stderr[-2000:]
    want = CFG.replace(method=dict(learner="resact", reward_source="dense", deterministic=True, direct_action=True,
                                   success_bonus=2.0),
                       reward=dict(w_lazy=0.0), bank=dict(admission="success"),
                       network=dict(residual_bound=config_lib.DIRECT_ACTION_SCALE),
                       train=dict(seed=4, total_steps=80),
                       retrieval=dict(use_instruction_filter=False, use_efficiency_prior=False))
    assert config_lib.from_dict(json.loads(out.stdout)) == want


def test_reward_statistics_update_from_the_kept_rewards(setup):
    """The running reward statistics (float64 reference): non-kept envs count as the kept ones' mean."""
    rng = np.random.default_rng(7)
    dense = rng.normal(0.6, 0.05, size=E).astype(np.float32)
    keep = np.arange(E) % 3 != 0
    norm = RunningNorm(jnp.asarray(0.5), jnp.asarray(0.01), jnp.asarray(True))
    update = jax.jit(setup["trainer"]._update_reward_norm)
    got = update(norm, jnp.asarray(dense), jnp.asarray(keep))
    batch = np.where(keep, dense, dense[keep].astype(np.float64).mean())
    mom = CFG.reward_norm.momentum
    np.testing.assert_allclose(float(got.mean), (1 - mom) * 0.5 + mom * batch.mean(), rtol=1e-6)
    np.testing.assert_allclose(float(got.var), (1 - mom) * 0.01 + mom * batch.var(), rtol=1e-5)
    fresh = update(RunningNorm(jnp.asarray(0.0), jnp.asarray(1.0), jnp.asarray(False)), jnp.asarray(dense),
                   jnp.asarray(keep))  # the first update takes the batch's moments
    np.testing.assert_allclose([float(fresh.mean), float(fresh.var)], [batch.mean(), batch.var()], rtol=1e-5)
    same = update(norm, jnp.asarray(dense), jnp.zeros(E, bool))
    assert float(same.mean) == 0.5 and float(same.var) == np.float32(0.01)


def test_a_bank_without_candidates_is_refused(setup):
    """--admission success with no base success leaves no row with a successor: every step would be masked."""
    s = CFG.shapes
    empty = bank_lib.create(64, s.token_shape, s.action_shape, s.instruction_dim, 4)
    lone = bank_lib.append_rollout(empty, jnp.ones((1,) + s.token_shape), jnp.ones((1,) + s.action_shape),
                                   jnp.ones(s.instruction_dim), True, 0)  # one step: no successor
    for bank in (empty, lone):
        with pytest.raises(UsageError, match="holds no step with a successor"):
            offline.require_candidates(CFG, bank, "b")
    offline.require_candidates(CFG, setup["bank"], "b")
    offline.require_candidates(CFG.replace(method=dict(learner="resact")), empty, "b")  # ResAct reads no row


def test_a_bank_of_another_origin_is_refused(setup):
    """An offline bank directory is reused only for the config and spec that collected it."""
    with pytest.raises(UsageError, match="collected with other seed .*seed 0, not 1"):
        experiment.offline_bank(CFG.replace(train=dict(seed=1)), setup["spec"], setup["bank_dir"])
    with pytest.raises(UsageError, match="collected with other overrides"):
        experiment.offline_bank(CFG, envs.spec(SUITE), setup["bank_dir"])


def test_initial_exploration_is_small_in_control_units():
    """SAC starts near its maximum entropy: the default preset's residual at init (mean ~0, std
    exp(init_log_std); test_networks checks the near-zero mean head), decoded by the suite's codec, must
    perturb the executed control by far less than the control range (so that training-time episodes still
    succeed) yet visibly (so that there is exploration). See envs/codec.py (LATENT_GAIN)."""
    from efn_jax.learning.residual import sample as sample_residual, scale as residual_scale

    net, scale = config_lib.default().network, residual_scale(config_lib.default())
    policy = envs.make("spatial").base_policy
    shape = (256,) + policy.shapes.action_shape
    controls = jax.random.uniform(jax.random.key(0), shape[:2] + (4,), minval=-0.5, maxval=0.5)
    base = policy.encode(controls)
    residual, _ = sample_residual(jnp.zeros(shape), jnp.full(shape, net.init_log_std), jax.random.key(5),
                                  scale)
    delta = np.asarray(policy.decode(base + residual) - controls)
    rms = float(np.sqrt(np.mean(delta ** 2)))
    assert 0.01 < rms < 0.1, rms
    # a saturated residual can still move a control entry by a useful amount
    emb = policy.codec.embedding  # [T_a, ctrl, D_a]
    reach = scale * np.abs(emb).sum(-1) / policy.codec.scale
    assert reach.min() > 0.25, reach.min()


def test_eq13_compares_the_frame_with_the_retrieved_row_and_the_next_frame_with_its_successor(setup):
    """The logged similarities of one actor step (float64 reference): s_cur = sim(F_t, F-hat) with F-hat the
    retrieved row, s_next = sim(F_{t+1}, F-hat+) with F-hat+ its successor, s_stay = sim(F_{t+1}, F_t). The four
    frames are unrelated, so reading the rows the other way round (or the frames) changes every value."""
    from brax.envs.base import State
    from efn_jax.retrieval.retrieval import Retrieved
    from efn_jax.running.trainer import EnvCarry
    from references import ref_sinkhorn

    trainer, bank, after = setup["trainer"], setup["bank"], setup["after"]
    rows = np.flatnonzero(np.asarray(bank.successor) >= 0)[[0, 5]]
    successors = np.asarray(bank.successor)[rows]
    rng = np.random.default_rng(13)
    f_t, f_next = (rng.normal(size=(2,) + CFG.shapes.token_shape).astype(np.float32) for _ in range(2))
    zeros = np.zeros(2, np.float32)
    state = lambda obs: State(pipeline_state=None, obs=jnp.asarray(obs), reward=jnp.asarray(zeros),
                              done=jnp.asarray(zeros), info=dict(last_success=jnp.asarray(zeros)))
    found = Retrieved(jnp.asarray(rows, jnp.int32), jnp.asarray(successors, jnp.int32), None, None, None, None,
                      jnp.ones(2, bool))
    ec = EnvCarry(state(f_t), None, None, found, None, None)
    *_, logs = trainer._rewards(bank, after.train, ec, state(f_next), jnp.zeros((2,) + CFG.shapes.action_shape))
    tokens = np.asarray(bank.tokens)
    want = dict(s_cur=[ref_sinkhorn(f_t[e], tokens[rows[e]])[1] for e in range(2)],
                s_next=[ref_sinkhorn(f_next[e], tokens[successors[e]])[1] for e in range(2)],
                s_stay=[ref_sinkhorn(f_next[e], f_t[e])[1] for e in range(2)])
    swapped = np.mean([ref_sinkhorn(f_next[e], tokens[rows[e]])[1] for e in range(2)])
    for name, values in want.items():
        np.testing.assert_allclose(float(logs[name]), np.mean(values), atol=2e-5, err_msg=name)
    assert abs(np.mean(want["s_next"]) - swapped) > 1e-3
    assert abs(np.mean(want["s_next"]) - np.mean(want["s_cur"])) > 1e-3


def test_resact_inputs_restart_with_every_episode(params):
    """ResAct-style inputs (F_t - F_{t-1}, a_{t-1}): after a step, the executed action and the frame it was taken
    in; where the step ended an episode, the new episode's first frame and base action, so its first context has a
    zero frame difference and a_{t-1} = a0 (App. B.4) exactly as the first episode's. The frozen controller starts
    the same way."""
    from efn_jax import learners
    from efn_jax.learners import resact as resact_learner
    from efn_jax.running.trainer import previous_step

    resact = CFG.replace(method=dict(learner="resact", reward_source="env"))  # the same actor, other inputs
    rng = np.random.default_rng(2)
    frame, executed, next_frame, next_base = (jnp.asarray(rng.normal(size=(2,) + shape), jnp.float32) for shape in
                                              (CFG.shapes.token_shape, CFG.shapes.action_shape) * 2)
    done = jnp.asarray([True, False])
    prev_tokens, prev_action = previous_step(done, frame, executed, next_frame, next_base)
    ctx = learners.context(resact, None, next_frame, next_base, None, prev_tokens, prev_action)
    np.testing.assert_array_equal(np.asarray(ctx.ret_tokens[0]), 0.0)  # a new episode: no difference yet
    np.testing.assert_array_equal(np.asarray(ctx.ret_action[0]), np.asarray(next_base[0]))
    np.testing.assert_array_equal(np.asarray(ctx.ret_tokens[1]), np.asarray(next_frame[1] - frame[1]))
    np.testing.assert_array_equal(np.asarray(ctx.ret_action[1]), np.asarray(executed[1]))
    control = learners.frozen(None, resact, params, None)
    first, memory, _ = control(SimpleNamespace(obs=next_frame), next_base, resact_learner.initial_memory(resact, 2), None)
    want = resact_learner.act(params, next_frame, next_base, next_frame, next_base, resact)
    np.testing.assert_allclose(np.asarray(first), np.asarray(want), atol=1e-6)
    assert bool(memory.started) and np.array_equal(np.asarray(memory.prev_action), np.asarray(first))


# ----------------------------------------------------------------------------------------------- stops and resumes
def test_the_training_state_is_sized_before_it_is_allocated(setup):
    from efn_jax.learning.sharding import tree_nbytes
    from efn_jax.running import footprint

    need = footprint.training_bytes(CFG, setup["spec"])
    assert need["replay"] == tree_nbytes(setup["before"].replay)
    assert need["replay"] + need["envs"] == tree_nbytes(setup["before"])


def interrupt_after_first_chunk(logged):
    """A log that sends this process SIGINT once the first chunk ran (the run's own handler takes it)."""
    def log(line):
        logged.append(line)
        if "compiled and ran the first chunk" in line:
            os.kill(os.getpid(), signal.SIGINT)
    return log


@pytest.mark.slow  # two in-process trainings (each traces its epoch again)
def test_ctrl_c_mid_epoch_checkpoints_and_the_resumed_run_is_the_uninterrupted_one(setup, tmp_path):
    """experiment.train stopped by SIGINT after the first chunk of an epoch of three saves its partial epoch; the
    resumed run trains exactly what was left and writes the run directory an uninterrupted run writes: its
    parameters equal six compiled chunks from the same start bit for bit, and its metrics.jsonl holds each epoch
    once."""
    from efn_jax import load_policy
    from efn_jax.running import checkpoint

    cfg = CFG.replace(train=dict(steps_per_epoch=15, total_steps=2 * 15 * E, eval_episodes=0))
    run = lambda d, **kw: experiment.train(cfg, setup["spec"], str(d), bank_dir=setup["bank_dir"], chunk_steps=5,
                                           command="python x", **kw)
    logged = []
    stopped = run(tmp_path / "run", log=interrupt_after_first_chunk(logged))
    assert stopped.status == "interrupted" and "in epoch 1" in stopped.message, stopped
    rows = read_metrics(tmp_path / "run")
    assert len(rows) == 1 and rows[0]["partial"]["steps"] in (5, 10)
    assert checkpoint.latest_step(str(tmp_path / "run" / "checkpoints")) == 1
    resumed_log = []
    resumed = run(tmp_path / "run", resume=True, log=resumed_log.append)
    assert any("steps into epoch 1" in line for line in resumed_log), resumed_log
    ev = check_run_dir(tmp_path / "run", cfg, resumed, resumed_log)  # the run directory of an uninterrupted run
    assert ev["skipped"] == "eval_episodes 0" and "efn" not in ev and resumed.eval == ev
    carry = setup["init"](jax.random.key(cfg.train.seed), setup["bank"])  # what train starts from
    for _ in range(6):
        carry, _ = setup["epoch"](carry, setup["bank"])  # the fixture's compiled 5-step epoch: one chunk
    for x, y in zip(jax.tree.leaves(load_policy(resumed.policy_dir).params),
                    jax.tree.leaves(carry.train.actor_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    got = read_metrics(tmp_path / "run")
    assert [(r["epoch"], r["env_steps"], "partial" in r) for r in got] == [(1, 15 * E, False), (2, 30 * E, False)]
    assert got[1]["grad_steps"] == float(carry.train.grad_steps)


def train_py_on_the_fixture(setup, run_dir, *extra, **popen):
    """train.py on the fixture's episodes and bank (--horizon), whose programs the persistent cache holds: epochs
    of 20 chunks of 5 actor steps (the fixture's compiled epoch)."""
    args = [sys.executable, os.path.join(ROOT, "train.py"), "--preset", "smoke", "--suite", SUITE, "--horizon",
            str(HORIZON), "--bank_dir", setup["bank_dir"], "--run_dir", str(run_dir), "--steps_per_epoch", "100",
            "--chunk_steps", "5", "--total_steps", str(2 * 100 * E), "--eval_episodes", "0", *extra]
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def sigint_after_first_chunk(proc, second_after: float | None = None) -> tuple[int, str, float]:
    """Waits for the first compiled chunk, sends SIGINT (and a second ``second_after`` seconds later): (status,
    stderr, seconds from the first signal to the exit)."""
    for line in proc.stdout:
        if "compiled and ran the first chunk" in line:
            break
    time.sleep(0.5)
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    if second_after is not None:
        time.sleep(second_after)
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err, time.time() - t0


@pytest.mark.slow  # three train.py processes (their programs cached by the fixture's)
def test_train_py_stops_on_sigint_mid_epoch_within_seconds_and_resumes_without_duplicates(setup, tmp_path):
    from efn_jax.running import checkpoint

    run = tmp_path / "run"
    code, err, took = sigint_after_first_chunk(train_py_on_the_fixture(setup, run))
    assert code == 130 and took < 15 and "Traceback" not in err, err[-3000:]
    assert "interrupted in epoch 1; checkpoint saved" in err
    rows = read_metrics(run)
    assert len(rows) == 1 and rows[0]["partial"] and checkpoint.latest_step(str(run / "checkpoints")) == 1
    resumed = train_py_on_the_fixture(setup, run, "--resume")
    out, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err[-3000:]
    assert [(r["epoch"], r["env_steps"]) for r in read_metrics(run)] == [(1, 100 * E), (2, 200 * E)]
    assert "steps into epoch 1" in out and "exported policy" in out
    # a second SIGINT exits at once, keeping the last checkpoint (or none, if it came during the first save)
    code, err, took = sigint_after_first_chunk(train_py_on_the_fixture(setup, tmp_path / "twice"), 0.2)
    assert code == 130 and took < 5 and "Traceback" not in err, err[-3000:]


@pytest.mark.slow  # a train.py process (its collection's programs cached by the fixture's)
def test_sigint_while_train_py_collects_its_bank_leaves_no_bank(setup, tmp_path):
    args = [sys.executable, os.path.join(ROOT, "train.py"), "--preset", "smoke", "--suite", SUITE, "--horizon",
            str(HORIZON), "--run_dir", str(tmp_path / "run")]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("bank: collecting"):
            break
    time.sleep(0.2)  # inside the collection (its first steps run in a few tenths of a second even when cached)
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.time() - t0 < 5 and "Traceback" not in err, err[-3000:]
    assert os.listdir(tmp_path / "run") == []  # no bank, no half-written copy of one, no config.json yet
