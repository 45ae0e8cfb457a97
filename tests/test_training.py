"""The vectorized residual-SAC loop and train.py end to end, on the real MJX suite with the smoke preset."""
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from efn_jax import bank as bank_lib, config as config_lib
from efn_jax.training import Trainer, context

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import train  # noqa: E402
CFG = config_lib.smoke()
SUITE = "spatial"
E = CFG.train.num_envs


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    # the same builders (and so the same compiled programs, via JAX's persistent cache) as train.py's smoke runs
    bank_dir = str(tmp_path_factory.mktemp("bank") / "bank")  # train.py's runs below reuse this offline bank
    bank, _ = train.offline_bank(CFG, SUITE, None, bank_dir)
    env, policy, _, horizon = train.make_env(SUITE, None, E)
    trainer = Trainer(CFG, env, policy, E)
    carry = jax.jit(trainer.init)(jax.random.key(1), bank)
    epoch = train.jit_epoch(trainer)  # donates its carry: pass copies of states a test reads again
    after, metrics = epoch(copy(carry), bank, CFG.train.steps_per_epoch)
    return dict(trainer=trainer, bank=bank, bank_dir=bank_dir, epoch=epoch, before=carry, after=after,
                metrics=metrics, horizon=horizon)


def copy(tree):
    return jax.tree.map(jnp.copy, tree)


@pytest.mark.slow  # two more compiles (~60 s on CI); train.py's end-to-end tests run the switched program
def test_one_compiled_evaluation_switches_between_efn_and_the_base_policy(setup):
    """train.py's final evaluation runs EFN and the base policy through one program (a traced use_residual). Its EFN
    episodes must be exactly those of the EFN-only program, and its base run starts from the same reset keys."""
    trainer, bank, horizon = setup["trainer"], setup["bank"], setup["horizon"]
    params, rng = setup["after"].train.actor_params, jax.random.key(3)
    switched = jax.jit(lambda u: trainer.evaluate(params, bank, rng, horizon, use_residual=u))
    own = jax.jit(lambda: trainer.evaluate(params, bank, rng, horizon, use_residual=True))()
    got, base = switched(jnp.asarray(True)), switched(jnp.asarray(False))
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


def test_gradient_steps_alone_run_on_the_learner_stream(setup):
    """On GPU, train.learner_stream = 1 puts the gradient steps, and nothing of the actor step, in one computation
    for stream 1; 0 puts nothing on another stream, and neither does any setting off GPU. Read from the epoch's
    jaxpr (the named scopes of training.py), staged for a GPU here on the CPU."""
    bank = setup["bank"]
    env, policy = setup["trainer"].env, setup["trainer"].policy
    for stream, platform in ((1, "gpu"), (0, "gpu"), (1, "cpu")):
        trainer = Trainer(CFG.replace(train=dict(learner_stream=stream)), env, policy, E, platform=platform)
        carry = jax.eval_shape(trainer.init, jax.random.key(0), bank)
        jaxpr = jax.make_jaxpr(trainer.epoch, static_argnums=2)(carry, bank, 1).jaxpr
        placed = [e for e in _equations(jaxpr) if e.primitive.name == "compute_on"]
        if (stream, platform) != (1, "gpu"):
            assert not placed
            continue
        assert len(placed) == 1 and placed[0].params["compute_type"] == "gpu_stream:1"
        inside = _scopes(_equations(placed[0].params["jaxpr"].jaxpr))
        assert {"replay_sample", "critic_target", "critic_update", "actor_update", "target_update"} <= inside
        assert not inside & {"env_step", "base_policy", "retrieval", "actor", "reward", "replay_insert"}
        assert {"env_step", "retrieval", "reward"} <= _scopes(_equations(jaxpr))


def test_gradient_steps_are_gated_by_a_select_not_a_cond(setup):
    """The gate "the replay holds a batch" selects the gradient steps' results: no ``cond`` of the epoch holds
    them (on GPU a cond copies its predicate to the host and waits, once per actor step). The gate itself is
    checked by test_epoch_runs_and_changes_parameters (exactly one actor step's gradient steps are kept)."""
    trainer, bank = setup["trainer"], setup["bank"]
    carry = jax.eval_shape(trainer.init, jax.random.key(0), bank)
    jaxpr = jax.make_jaxpr(trainer.epoch, static_argnums=2)(carry, bank, 1).jaxpr
    conds = [e for e in _equations(jaxpr) if e.primitive.name == "cond"]
    for branch in (b for e in conds for b in e.params["branches"]):
        assert not _scopes(_equations(branch.jaxpr)) & {"replay_sample", "critic_update", "actor_update"}
    assert {"replay_sample", "critic_update", "actor_update"} <= _scopes(_equations(jaxpr))


@pytest.mark.slow  # one more compile of the smoke epoch
def test_learner_stream_does_not_change_what_is_learned(setup):
    """The GPU program with the gradient steps in their own computation for stream 1 (run here on the CPU, which
    ignores the stream) learns what the one-stream program learns from the same start, to float rounding. The
    one-stream epoch is the fixture's: the same key and steps, and off GPU no stream is ever placed."""
    trainer, bank, after = setup["trainer"], setup["bank"], setup["after"]
    gpu_program = Trainer(CFG.replace(train=dict(learner_stream=1)), trainer.env, trainer.policy, E,
                          platform="gpu")  # the stream-1 program; runs on CPU
    carry = jax.jit(gpu_program.init)(jax.random.key(1), bank)
    streamed, _ = jax.jit(gpu_program.epoch, static_argnums=2)(carry, bank, CFG.train.steps_per_epoch)
    assert int(after.train.grad_steps) == int(streamed.train.grad_steps) > 0
    for name in ("actor_params", "critic_params", "target_critic_params"):
        got, want = (jax.tree.leaves(getattr(c.train, name)) for c in (after, streamed))
        scale = max(float(np.max(np.abs(w))) for w in want)
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=0, atol=1e-5 * scale, err_msg=name)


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


def test_only_the_resact_replay_stores_the_previous_frame(setup):
    """EFN's replay rows hold no F_{t-1} (only the ResAct-style inputs read it); ResAct's hold all of it. The
    ResAct epoch is traced, not compiled: its insert must accept the rows its actor step builds."""
    trainer, bank = setup["trainer"], setup["bank"]
    resact = Trainer(CFG.replace(sac=dict(use_retrieval=False, reward_source="env")), trainer.env, trainer.policy, E)
    width = lambda t: t.replay_buffer._data_shape[1]
    assert width(resact) - width(trainer) == CFG.shapes.num_tokens * CFG.shapes.token_dim
    carry = jax.eval_shape(resact.init, jax.random.key(0), bank)
    after, _ = jax.eval_shape(lambda c, b: resact.epoch(c, b, 1), carry, bank)
    assert after.replay.data.shape == (CFG.sac.replay_capacity, width(resact))
    _, batch = jax.eval_shape(resact.replay_buffer.sample, after.replay)
    assert batch.prev_tokens.shape == (CFG.sac.batch_size, *CFG.shapes.token_shape)


def test_resume_from_checkpoint_equals_uninterrupted(setup, tmp_path):
    from efn_jax import checkpoint

    trainer, bank, epoch = setup["trainer"], setup["bank"], setup["epoch"]
    steps = CFG.train.steps_per_epoch
    straight, straight_metrics = epoch(copy(setup["after"]), bank, steps)
    checkpoint.save_checkpoint(str(tmp_path / "ckpt"), 1, setup["after"])
    template = jax.jit(trainer.init)(jax.random.key(99), bank)  # a different state of the same structure
    restored = checkpoint.restore_checkpoint(str(tmp_path / "ckpt"), template)
    resumed, resumed_metrics = epoch(restored, bank, steps)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in straight_metrics:
        np.testing.assert_array_equal(np.asarray(straight_metrics[k]), np.asarray(resumed_metrics[k]))


# ----------------------------------------------------------------------------- train.py as a user runs it
def train_cmd(run_dir, bank_dir, *args):
    return [sys.executable, os.path.join(ROOT, "train.py"), "--preset", "smoke", "--suite", SUITE, "--run_dir",
            str(run_dir), "--bank_dir", str(bank_dir), *args]


def read_metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def interrupted_then_resumed(setup, tmp_path_factory):
    """train.py stopped by Ctrl-C after its first epoch, then resumed to one epoch more, as a user would (on the
    fixture's offline bank, which both runs find matching and reuse)."""
    run_dir, bank_dir = tmp_path_factory.mktemp("cli") / "run", setup["bank_dir"]
    per_epoch = CFG.train.steps_per_epoch * E
    proc = subprocess.Popen(train_cmd(run_dir, bank_dir, "--total_steps", str(10_000 * per_epoch),
                                      "--checkpoint_every", "10000"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = run_dir / "metrics.jsonl"
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None and not (metrics.exists() and metrics.read_text()):
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, interrupt_err = proc.communicate(timeout=600)
    stopped_at = len(read_metrics(run_dir))
    from efn_jax import checkpoint

    latest = checkpoint.latest_step(str(run_dir / "checkpoints"))
    resumed = subprocess.run(train_cmd(run_dir, bank_dir, "--total_steps", str((stopped_at + 1) * per_epoch),
                                       "--checkpoint_every", "10000", "--resume"),
                             cwd=ROOT, capture_output=True, text=True, timeout=900)
    return dict(run_dir=run_dir, code=proc.returncode, err=interrupt_err, stopped_at=stopped_at, latest=latest,
                resumed=resumed)


def test_sigint_saves_a_loadable_checkpoint(interrupted_then_resumed):
    r = interrupted_then_resumed
    assert r["code"] == 130, r["err"][-2000:]
    assert "checkpoint" in r["err"] and r["latest"] == r["stopped_at"] >= 1


def test_train_py_resumes_then_writes_metrics_eval_and_export(interrupted_then_resumed):
    r = interrupted_then_resumed
    assert r["resumed"].returncode == 0, r["resumed"].stderr[-3000:]
    assert f"resumed from epoch {r['stopped_at']}" in r["resumed"].stdout
    run = r["run_dir"]
    assert [m["epoch"] for m in read_metrics(run)] == list(range(1, r["stopped_at"] + 2))
    assert (run / "config.json").exists() and (run / "tb").is_dir() and any((run / "tb").iterdir())
    ev = json.loads((run / "eval.json").read_text())
    assert ev["efn"]["episodes"] == ev["base"]["episodes"] == CFG.train.eval_episodes
    # what RESULTS.md needs: the exact command, the device and the wall time of each step
    saved = json.loads((run / "config.json").read_text())
    assert ev["command"] == saved["command"] and ev["command"].startswith("python train.py ")
    assert "--resume" in ev["command"] and ev["device"] == saved["device"] == "cpu"
    w = ev["wall"]
    assert all(w[k] >= 0 for k in ("bank_s", "train_s", "eval_s")) and w["total_s"] >= w["train_s"] + w["eval_s"]
    from efn_jax import load_policy

    policy = load_policy(str(run / "policy"))
    s = policy.config.shapes
    out, info = policy.act(jnp.zeros(s.token_shape), jnp.zeros(s.action_shape), jnp.ones(s.instruction_dim),
                           jax.random.key(0))
    assert out.shape == s.action_shape and np.all(np.isfinite(np.asarray(out)))
    assert "device:" in r["resumed"].stdout and "exported policy" in r["resumed"].stdout


def run_train(*args, timeout=300):
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--preset", "smoke", *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_bad_flags_give_one_line_errors(tmp_path):
    out = run_train("--run_dir", "/proc/forbidden")
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "not writable" in out.stderr
    out = run_train("--suite", "nonexistent", "--run_dir", str(tmp_path / "x"))
    assert out.returncode == 2 and "unknown suite" in out.stderr and "Traceback" not in out.stderr
    out = run_train("--run_dir", str(tmp_path / "y"), "--resume")
    assert out.returncode == 2 and "nothing to resume" in out.stderr
    old_run = tmp_path / "old"  # a run saved on other envs (config.json with an older env_version)
    old_run.mkdir()
    (old_run / "config.json").write_text(json.dumps(dict(suite="spatial", tasks=None, env_version=envs.ENV_VERSION - 1,
                                                         config=config_lib.to_dict(config_lib.default()))))
    out = run_train("--run_dir", str(old_run), "--resume")
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert f"trained on ENV_VERSION {envs.ENV_VERSION - 1}" in out.stderr
    out = run_train("--preset", "huge", "--run_dir", str(tmp_path / "z"))
    assert out.returncode == 2 and "unknown preset" in out.stderr
    out = run_train("--eval_episodes", "-1", "--run_dir", str(tmp_path / "w"))
    assert out.returncode == 2 and "--eval_episodes must be >= 0" in out.stderr
    # the paper's shapes are not the shipped suites': refused before any bank is built or allocated
    out = run_train("--preset", "paper", "--run_dir", str(tmp_path / "p"), "--bank_dir", str(tmp_path / "pb"))
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0, out.stderr[-2000:]
    assert "config 'paper' was built for tokens (256, 4096)" in out.stderr and "gives (16, 64)" in out.stderr
    assert not (tmp_path / "pb").exists()


def test_reward_statistics_update_from_the_kept_rewards(setup):
    """The running reward statistics (float64 reference): non-kept envs count as the kept ones' mean."""
    from efn_jax import sac

    rng = np.random.default_rng(7)
    dense = rng.normal(0.6, 0.05, size=E).astype(np.float32)
    keep = np.arange(E) % 3 != 0
    norm = sac.RunningNorm(jnp.asarray(0.5), jnp.asarray(0.01), jnp.asarray(True))
    update = jax.jit(setup["trainer"]._update_reward_norm)
    got = update(norm, jnp.asarray(dense), jnp.asarray(keep))
    batch = np.where(keep, dense, dense[keep].astype(np.float64).mean())
    mom = CFG.sac.norm_momentum
    np.testing.assert_allclose(float(got.mean), (1 - mom) * 0.5 + mom * batch.mean(), rtol=1e-6)
    np.testing.assert_allclose(float(got.var), (1 - mom) * 0.01 + mom * batch.var(), rtol=1e-5)
    fresh = update(sac.RunningNorm(jnp.asarray(0.0), jnp.asarray(1.0), jnp.asarray(False)), jnp.asarray(dense),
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
        with pytest.raises(train.UsageError, match="holds no step with a successor"):
            train.require_candidates(CFG, bank, "b")
    train.require_candidates(CFG, setup["bank"], "b")
    train.require_candidates(CFG.replace(sac=dict(use_retrieval=False)), empty, "b")  # ResAct reads no bank row


def test_eval_episodes_zero_skips_the_final_evaluation_and_still_exports(setup, tmp_path):
    out = run_train("--suite", SUITE, "--run_dir", str(tmp_path / "run"), "--bank_dir", setup["bank_dir"],
                    "--eval_episodes", "0")
    assert out.returncode == 0, out.stderr[-3000:]
    ev = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert ev["skipped"] == "--eval_episodes 0" and "efn" not in ev and "base" not in ev
    assert ev["env_steps"] == CFG.train.total_steps and ev["wall"]["train_s"] > 0
    assert "eval " not in out.stdout and "exported policy" in out.stdout
    from efn_jax import load_policy

    assert load_policy(str(tmp_path / "run" / "policy")).config.shapes == CFG.shapes


def test_initial_exploration_is_small_in_control_units():
    """SAC starts near its maximum entropy: the default preset's residual at init (mean ~0, std
    exp(init_log_std); test_networks checks the near-zero mean head), decoded by the suite's codec, must
    perturb the executed control by far less than the control range (so that training-time episodes still
    succeed) yet visibly (so that there is exploration). See envs/codec.py (LATENT_GAIN)."""
    from efn_jax.networks import sample_residual

    net = config_lib.default().network
    policy = envs.make("spatial").base_policy
    shape = (256,) + policy.shapes.action_shape
    controls = jax.random.uniform(jax.random.key(0), shape[:2] + (4,), minval=-0.5, maxval=0.5)
    base = policy.encode(controls)
    residual, _ = sample_residual(jnp.zeros(shape), jnp.full(shape, net.init_log_std), jax.random.key(5),
                                  net.residual_scale)
    delta = np.asarray(policy.decode(base + residual) - controls)
    rms = float(np.sqrt(np.mean(delta ** 2)))
    assert 0.01 < rms < 0.1, rms
    # a saturated residual can still move a control entry by a useful amount
    emb = policy.codec.embedding  # [T_a, ctrl, D_a]
    reach = net.residual_scale * np.abs(emb).sum(-1) / policy.codec.scale
    assert reach.min() > 0.25, reach.min()
