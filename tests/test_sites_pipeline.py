"""The deployment-site pipeline end to end on CPU (real MJX, tiny budgets): train at two training sites with the
``sites`` preset's context, then evaluate the frozen policy at two held-out sites from a bank collected there
(``EvalSettings.fresh_bank``), with the volume curve, growth from one rollout per task and site, and the dependence
table's other_site variant. It checks the plumbing (site-scoped retrieval, executed actions in the bank, the eval
bank's origin), not learning: that is ``test_learning_sites``."""
import json
import os

import jax
import numpy as np
import pytest

import envs
from efn_jax import config as config_lib
from efn_jax.evaluation import dependence, pipeline
from efn_jax.memory import bank_io
from efn_jax.running import experiment, runs

TASK = envs.list_tasks("object")[0].split("/", 1)[1]
HORIZON = 10
TRAIN, HELD_OUT = (0, 2), (1000, 2)
CFG = config_lib.smoke().replace(method=dict(experience_context="transition", retrieved_action="executed"),
                                 train=dict(eval_episodes=0))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    base = tmp_path_factory.mktemp("sites")
    spec = envs.spec("object", TASK, sites=TRAIN, horizon=HORIZON)
    result = experiment.train(CFG, spec, str(base / "run"), bank_dir=str(base / "bank"), log=lambda *_: None)
    return dict(base=base, spec=spec, result=result)


@pytest.mark.slow  # a training epoch's and two rollouts' compiles
def test_sites_train_then_evaluate_at_held_out_sites(trained, tmp_path, monkeypatch):
    assert trained["result"].status == "done"
    spec = trained["spec"]
    assert spec.num_sites == 2 and spec.identity["overrides"]["sites"] == list(TRAIN)
    bank = bank_io.load(str(trained["base"] / "bank"))
    sites = set(np.asarray(bank.rollout_site)[np.asarray(bank.rollout_valid)].tolist())
    assert sites <= set(range(*TRAIN)) and len(sites) >= 1  # the offline bank was collected at the training sites
    monkeypatch.chdir(tmp_path)  # the fresh bank is cached under runs/banks
    held = envs.spec("object", TASK, sites=HELD_OUT, horizon=HORIZON)
    run = runs.read_run(str(trained["base"] / "run"), envs.ENV_VERSION)
    settings = pipeline.EvalSettings(methods=("base", "efn"), vol=(4,), episodes_per_task=4, wave_envs=8,
                                       start_rollouts=1, fresh_bank=True, volume_curve=(0, 1), plots=False)
    out = pipeline.evaluate_suite(held, run, settings, str(tmp_path / "eval"))
    fresh = bank_io.load(next(str(p.parent) for p in (tmp_path / "runs" / "banks").glob("*/meta.json")))
    fresh_sites = set(np.asarray(fresh.rollout_site)[np.asarray(fresh.rollout_valid)].tolist())
    assert fresh_sites and fresh_sites <= set(range(HELD_OUT[0], sum(HELD_OUT)))  # never a training site
    curve = out["volume_curve"]  # the base policy's row at every V beside EFN's
    assert [(p["method"], p["rollouts"]) for p in curve] == [("base", 0), ("efn", 0), ("base", 1), ("efn", 1)]
    assert curve[1]["stored"] == 0
    assert out["offline_bank"]["rollouts"] <= len(fresh_sites)  # at most one per task and site to start with
    efn = out["methods"]["efn_vol4"]
    assert efn["final_bank"]["rollouts"] >= out["offline_bank"]["rollouts"]
    deps = dependence.evaluate_suite(held, run, settings)
    assert set(deps["variants"]) >= {"real", "permuted", "empty", "current_frame"}  # other_task: one task here
    assert ("other_site" in deps["variants"]) == (len(fresh_sites) > 1)
    json.dumps(deps, default=float)  # JSON-able, as eval.py writes it
    assert os.path.isdir(str(trained["base"] / "run" / "policy"))
    assert jax.tree.leaves(bank)  # the bank loads with its executed actions and sites
