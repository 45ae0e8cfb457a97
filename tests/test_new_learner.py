"""A learner added from outside efn-jax is one module and one registry line: tests/fixtures/plain_learner.py (a
plain residual on the frame and the base action) and an entry point of the group ``efn_jax.learners`` naming it,
written here as the metadata of an installed distribution in a directory put on PYTHONPATH. Nothing else changes:
train.py trains it (``--method plain``) and eval.py scores its checkpoint as a baseline row."""
import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "fixtures", "plain_learner.py")
NAME = "plain"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A directory holding the learner's module and its distribution's entry point."""
    site = tmp_path_factory.mktemp("site")
    shutil.copy(FIXTURE, site / "plain_learner.py")
    info = site / "plain_learner-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: plain-learner\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[efn_jax.learners]\n{NAME} = plain_learner:LEARNER\n")
    return site


def run(site, script: str, *args, timeout: int = 60):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), ROOT]))
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_train_py_offers_the_new_learner_with_its_own_settings(site):
    printed = run(site, "train.py", "--preset", "smoke", "--method", NAME, "--print_config")
    assert printed.returncode == 0, printed.stderr[-3000:]
    method = json.loads(printed.stdout)["method"]
    assert method["learner"] == NAME and method["reward_source"] == "env"  # its declaration's --method settings


@pytest.mark.slow  # a smoke training, its export and an evaluation of it (~2 min on 2 cores, ~50 s cached)
def test_the_new_learner_trains_and_evaluates_through_the_command_lines(site, tmp_path):
    run_dir = tmp_path / f"{NAME}-spatial"
    trained = run(site, "train.py", "--preset", "smoke", "--method", NAME, "--suite", "spatial", "--horizon", "8",
                  "--total_steps", "40", "--eval_episodes", "8", "--run_dir", str(run_dir), timeout=900)
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert f"eval {NAME:>6}: success" in trained.stdout and (run_dir / "policy").is_dir()
    out = tmp_path / "eval"
    evaluated = run(site, "eval.py", "--checkpoint", str(run_dir), "--methods", f"base,{NAME}",
                    "--baseline_checkpoints", f"{NAME}={run_dir}", "--episodes_per_task", "1", "--wave_envs", "8",
                    "--vol", "2", "--no_plots", "--out", str(out), timeout=900)
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    assert "+Plain" in evaluated.stdout
    methods = json.loads((out / "results.json").read_text())["suites"]["spatial"]["methods"]
    assert list(methods) == ["base", NAME] and all("summary" in m for m in methods.values())
