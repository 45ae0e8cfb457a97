"""train.py and eval.py refuse, in one line and within seconds, what would overwrite a run or could not work:
a directory holding a finished, interrupted or foreign run (nothing in it changes), a damaged exported policy,
and site options a checkpoint was not trained for. The runs are written by hand in the layout experiment.train
writes (an exported smoke policy and its config.json); nothing trains."""
import json
import os
import shutil
import time

import jax
import jax.numpy as jnp
import pytest

import envs
from efn_jax import config as config_lib
from efn_jax.memory import bank as bank_lib
from efn_jax.running import checkpoint
from scripts import load_script

CFG = config_lib.smoke()


def refused(main, argv, prog, capsys) -> tuple[str, float]:
    """(the one line ``main(argv)`` refuses ``argv`` with, seconds it took)."""
    t0 = time.time()
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    took = time.time() - t0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err[-3000:]
    assert "Traceback" not in err
    return lines[0], took


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, params):
    """A run directory as a finished train.py --preset smoke --suite spatial leaves it (config.json, a checkpoint,
    metrics.jsonl, policy/)."""
    run = tmp_path_factory.mktemp("runs") / "finished"
    run.mkdir()
    spec = envs.spec("spatial")
    (run / "config.json").write_text(json.dumps(dict(spec.identity, config=config_lib.to_dict(CFG), command="x")))
    (run / "metrics.jsonl").write_text(json.dumps(dict(epoch=1, env_steps=40)) + "\n")
    checkpoint.save_checkpoint(str(run / "checkpoints"), 1, {"x": jnp.arange(3.0)})
    s = CFG.shapes
    bank = bank_lib.create(64, s.token_shape, s.action_shape, s.instruction_dim, 4, num_tasks=spec.num_task_ids)
    bank = jax.jit(bank_lib.append_rollout)(bank, jnp.ones((3,) + s.token_shape), jnp.ones((3,) + s.action_shape),
                                            jnp.ones(s.instruction_dim), True, spec.task_ids[0])
    checkpoint.export_policy(str(run / "policy"), params, CFG, bank)
    return run


def snapshot(path) -> dict:
    return {os.path.join(d, f): open(os.path.join(d, f), "rb").read() for d, _, files in os.walk(path) for f in files}


def test_train_into_a_finished_run_is_refused_before_anything_changes(finished_run, capsys):
    cli = load_script("train_cli", "train.py")
    before = snapshot(finished_run)
    line, took = refused(cli.main, ["--preset", "smoke", "--sites", "none", "--run_dir", str(finished_run),
                                    "--set", "sac.batch_size=64"], "train.py", capsys)
    assert "holds a finished run" in line and "pass --resume" in line and took < 30
    assert snapshot(finished_run) == before


def test_resume_with_other_flags_is_refused_naming_them(finished_run, capsys):
    cli = load_script("train_cli", "train.py")
    before = snapshot(finished_run)
    line, _ = refused(cli.main, ["--preset", "smoke", "--run_dir", str(finished_run), "--resume", "--set",
                                 "sac.batch_size=64"], "train.py", capsys)
    assert "config differs" in line and "sac.batch_size 32 -> 64" in line
    assert snapshot(finished_run) == before


def test_train_into_a_foreign_directory_is_refused(tmp_path, capsys):
    cli = load_script("train_cli", "train.py")
    (tmp_path / "thesis.tex").write_text("mine")
    line, _ = refused(cli.main, ["--preset", "smoke", "--run_dir", str(tmp_path)], "train.py", capsys)
    assert "holds no train.py run" in line and sorted(os.listdir(tmp_path)) == ["thesis.tex"]


@pytest.mark.parametrize("damage, said", [
    ("truncate", "File is not a zip file"), ("flip", "Bad CRC-32")])
def test_eval_of_a_damaged_policy_names_the_file_and_how_to_recover(finished_run, tmp_path, damage, said, capsys):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    params_file = run / "policy" / "actor_params.npz"
    data = bytearray(params_file.read_bytes())
    if damage == "truncate":
        data = data[:len(data) // 2]
    else:
        data[200] ^= 0xFF
    params_file.write_bytes(bytes(data))
    cli = load_script("eval_cli", "eval.py")
    line, took = refused(cli.main, ["--checkpoint", str(run), "--methods", "base,efn", "--no_plots", "--out",
                                    str(tmp_path / "out")], "eval.py", capsys)
    assert "actor_params.npz' is damaged" in line and said in line and "train.py --resume" in line, line


@pytest.mark.parametrize("sites", ["train", "heldout", "heldout2"])
def test_eval_at_sites_of_a_run_trained_without_them_is_refused_before_work(finished_run, tmp_path, sites, capsys):
    cli = load_script("eval_cli", "eval.py")
    line, took = refused(cli.main, ["--checkpoint", str(finished_run), "--sites", sites, "--out",
                                    str(tmp_path / "out")], "eval.py", capsys)
    assert f"trained without deployment sites, so --sites {sites} does not match it" in line and took < 30
    assert not (tmp_path / "out").exists()


def test_train_py_enables_the_compilation_cache_jax_was_imported_without():
    """JAX reads JAX_COMPILATION_CACHE_DIR at import, before train.py could set it: the cache is set directly."""
    cli = load_script("train_cli", "train.py")
    before = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert cli.enable_compilation_cache(jax) == os.path.expanduser(cli.COMPILATION_CACHE)
        jax.config.update("jax_compilation_cache_dir", "/elsewhere")
        assert cli.enable_compilation_cache(jax) == "/elsewhere"  # the user's own stands
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_a_bank_whose_origin_cannot_be_read_is_refused(finished_run, tmp_path, capsys):
    bank = tmp_path / "bank"
    shutil.copytree(finished_run / "policy" / "bank", bank)
    (bank / "origin.json").write_text("{torn")
    cli = load_script("train_cli", "train.py")
    line, _ = refused(cli.main, ["--preset", "smoke", "--run_dir", str(tmp_path / "run"), "--bank_dir", str(bank)],
                      "train.py", capsys)
    assert "origin.json' cannot be read" in line and "remove the bank directory" in line
    assert not (tmp_path / "run").exists()
