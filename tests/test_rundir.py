"""The run directory's checks and writes (efn_jax.running.rundir, efn_jax.running.atomic) on real directories: what a run may start
in, what a resumed run keeps of metrics.jsonl, and writes that leave no partial file. Checkpoints are real orbax
steps of a tiny tree; nothing here compiles an MJX program."""
import json
import os

import jax.numpy as jnp
import pytest

from efn_jax import config as config_lib
from efn_jax.errors import UsageError
from efn_jax.running import atomic, checkpoint, rundir

IDENTITY = dict(env_version=1, suite="spatial", tasks=None, physics="jax")
CFG = config_lib.smoke()


def make_run(path, *, config=True, rows=(), checkpoint_step=None, policy=False):
    """A run directory as experiment.train leaves it at some point."""
    path.mkdir(parents=True, exist_ok=True)
    if config:
        atomic.write_json(str(path / "config.json"), dict(IDENTITY, config=config_lib.to_dict(CFG), command="x"))
    if rows:
        (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if checkpoint_step is not None:
        checkpoint.save_checkpoint(str(path / "checkpoints"), checkpoint_step, {"x": jnp.arange(3.0)})
    if policy:
        (path / "policy").mkdir()
        (path / "policy" / "config.json").write_text("{}")
    return str(path)


def refusal(path, resume=False) -> str:
    with pytest.raises(UsageError) as info:
        rundir.check_start(rundir.inspect(path), resume)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_a_new_or_empty_directory_may_start(tmp_path):
    rundir.check_start(rundir.inspect(str(tmp_path / "new")), resume=False)
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".config.json.abc.tmp").write_text("")  # a write stopped before its rename
    rundir.check_start(rundir.inspect(str(tmp_path / "empty")), resume=False)
    assert not (tmp_path / "new").exists()  # inspecting writes nothing


def test_a_finished_run_is_refused_without_resume_saying_what_to_pass(tmp_path):
    run = make_run(tmp_path / "run", rows=[dict(epoch=1, env_steps=40)], checkpoint_step=1, policy=True)
    assert "holds a finished run" in refusal(run) and "--resume" in refusal(run) and "--run_dir" in refusal(run)
    rundir.check_start(rundir.inspect(run), resume=True)


def test_an_interrupted_run_is_refused_without_resume(tmp_path):
    run = make_run(tmp_path / "run", rows=[dict(epoch=1, env_steps=40)], checkpoint_step=1)
    assert "holds an unfinished run (checkpoint 1); pass --resume" in refusal(run)


def test_a_foreign_directory_is_refused_resumed_or_not(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("my files")
    assert "holds no train.py run (no config.json)" in refusal(str(tmp_path / "mine"))
    assert "nothing to resume" in refusal(str(tmp_path / "mine"), resume=True)
    (tmp_path / "file").write_text("")
    assert "is a file" in refusal(str(tmp_path / "file"))


def test_a_run_stopped_before_its_config_starts_over_where_its_bank_is(tmp_path):
    """Its bank/ alone (a saved bank: meta.json) is what a run leaves that stopped before it wrote config.json: it
    starts over there without --resume (offline.check then reuses the bank where it is this run's), and there is
    nothing to resume. A bank/ that holds no saved bank, or beside other files, is not."""
    run = tmp_path / "run"
    (run / "bank").mkdir(parents=True)
    (run / "bank" / "meta.json").write_text("{}")
    (run / ".bank.old-abc").mkdir()  # a temporary beside it
    rundir.check_start(rundir.inspect(str(run)), resume=False)
    assert "nothing to resume in" in refusal(str(run), resume=True)
    (run / "notes.txt").write_text("my files")
    assert "holds no train.py run (no config.json)" in refusal(str(run))
    (tmp_path / "other" / "bank").mkdir(parents=True)
    assert "holds no train.py run (no config.json)" in refusal(str(tmp_path / "other"))


def test_logged_epochs_without_a_checkpoint_are_kept(tmp_path):
    run = make_run(tmp_path / "run", rows=[dict(epoch=1, env_steps=40)])
    assert "1 logged epochs but no checkpoint" in refusal(run)
    found = rundir.inspect(run)
    with pytest.raises(UsageError, match="never checkpointed.*new --run_dir"):
        rundir.check_checkpoint(found)


def test_a_run_stopped_before_its_first_checkpoint_starts_over(tmp_path):
    """config.json and a partial row (a second Ctrl-C during the first save) hold nothing a resume could use."""
    run = make_run(tmp_path / "run", rows=[dict(epoch=1, env_steps=24, partial=dict(steps=3, seconds=1.0))])
    rundir.check_start(rundir.inspect(run), resume=False)
    with pytest.raises(UsageError, match="saved no checkpoint to resume from; start it over without --resume$"):
        rundir.check_checkpoint(rundir.inspect(run))


def test_a_resumed_run_must_match_naming_what_differs(tmp_path):
    saved = dict(IDENTITY, config=config_lib.to_dict(CFG))
    rundir.check_resumable(saved, CFG.replace(train=dict(total_steps=10 * CFG.train.total_steps)), IDENTITY, "r")
    with pytest.raises(UsageError, match=r"config differs .*\(sac\.batch_size 32 -> 64\)"):
        rundir.check_resumable(saved, CFG.replace(sac=dict(batch_size=64)), IDENTITY, "r")
    with pytest.raises(UsageError, match="was trained on"):
        rundir.check_resumable(saved, CFG, dict(IDENTITY, suite="long"), "r")


def test_a_resumed_run_derives_its_residual_scale_again_but_keeps_its_bound(tmp_path):
    """The latent scale the saved run derived is not compared (the resumed run derives it again from its bound and
    bank); the bound is."""
    saved = dict(IDENTITY, config=config_lib.to_dict(CFG.replace(network=dict(residual_scale=0.17))))
    rundir.check_resumable(saved, CFG, IDENTITY, "r")
    with pytest.raises(UsageError, match=r"config differs .*\(network\.residual_bound 0\.125 -> 0\.5\)"):
        rundir.check_resumable(saved, CFG.replace(network=dict(residual_bound=0.5)), IDENTITY, "r")


def test_resume_keeps_the_rows_up_to_its_checkpoint_and_the_partial_row_there():
    rows = [dict(epoch=1, env_steps=40), dict(epoch=2, env_steps=80),
            dict(epoch=3, env_steps=96, partial=dict(steps=2, seconds=1.0))]
    assert rundir.rows_to_resume(rows, 96) == (rows[:2], rows[2])
    assert rundir.rows_to_resume(rows, 80) == (rows[:2], None)  # resumed at epoch 2: the partial row is trained again
    assert rundir.rows_to_resume(rows + [dict(epoch=3, env_steps=120)], 40) == (rows[:1], None)


def test_metrics_log_replaces_a_partial_row_and_writes_atomically(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    log = rundir.MetricsLog(path)
    log.add(dict(epoch=1, env_steps=40))
    log.add(dict(epoch=2, env_steps=48, partial=dict(steps=1, seconds=0.1)))
    log.add(dict(epoch=2, env_steps=80))
    assert rundir.read_metrics(path) == [dict(epoch=1, env_steps=40), dict(epoch=2, env_steps=80)]
    assert os.listdir(tmp_path) == ["metrics.jsonl"]  # no temporary file left
    rundir.MetricsLog(str(tmp_path / "other.jsonl"), enabled=False).add(dict(epoch=1))
    assert not (tmp_path / "other.jsonl").exists()


def test_a_torn_last_row_is_dropped_and_a_damaged_row_refused(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"epoch": 1, "env_steps": 40}\n{"epoch": 2, "env_')
    assert rundir.read_metrics(str(path)) == [dict(epoch=1, env_steps=40)]
    path.write_text('{"epoch": 1}\ngarbage\n{"epoch": 3}\n')
    with pytest.raises(UsageError, match="line 2 is not a JSON object"):
        rundir.read_metrics(str(path))


def test_atomic_writes_get_the_mode_a_plain_open_gives(tmp_path):
    mask = os.umask(0o022)
    try:
        atomic.write_json(str(tmp_path / "config.json"), {})
        assert os.stat(tmp_path / "config.json").st_mode & 0o777 == 0o644
    finally:
        os.umask(mask)


def test_atomic_writes_replace_whole_files(tmp_path):
    path = str(tmp_path / "config.json")
    atomic.write_json(path, dict(a=1))
    atomic.write_json(path, dict(a=2))
    assert json.loads(open(path).read()) == dict(a=2) and os.listdir(tmp_path) == ["config.json"]
    with pytest.raises(TypeError):
        atomic.write_json(path, dict(a=object()))  # fails before the rename: the old file stands
    assert json.loads(open(path).read()) == dict(a=2) and os.listdir(tmp_path) == ["config.json"]


def test_a_grown_bank_resumes_with_the_checkpoint_it_was_saved_with(tmp_path, append_info):
    from efn_jax.memory import bank as bank_lib

    s = CFG.shapes
    bank = bank_lib.create(32, s.token_shape, s.action_shape, s.instruction_dim, 4)
    bank = append_info(bank, jnp.ones((3,) + s.token_shape), jnp.ones((3,) + s.action_shape),
                       jnp.ones(s.instruction_dim), True, 0)[0]
    run = str(tmp_path)
    assert rundir.grown_bank(run, 3, [1, 2, 3]) == (3, None)  # none saved: the offline bank serves
    rundir.save_grown_bank(bank, run, 2)  # killed after checkpoint 3, before its bank: resume from 2
    step, loaded = rundir.grown_bank(run, 3, [1, 2, 3])
    assert step == 2 and int(bank_lib.num_rollouts(loaded)) == 1
    with pytest.raises(UsageError, match="belongs to checkpoint 2, which is not kept"):
        rundir.grown_bank(run, 5, [4, 5])
    os.remove(tmp_path / "grown_bank" / "checkpoint.json")  # saved before stamps: the latest checkpoint's
    assert rundir.grown_bank(run, 3, [1, 2, 3])[0] == 3
    (tmp_path / "grown_bank" / "checkpoint.json").write_text("{torn")
    with pytest.raises(UsageError, match="checkpoint.json' cannot be read"):
        rundir.grown_bank(run, 3, [1, 2, 3])
    rundir.save_grown_bank(bank, run, 3)
    (tmp_path / "grown_bank" / "steps.jsonl").write_text("")
    with pytest.raises(UsageError, match="grown bank .* cannot be used: steps.jsonl"):
        rundir.grown_bank(run, 3, [1, 2, 3])
