"""The site learner on the real MJX path at CPU size (``config.sites_cpu``): trained at the training sites of one
object task from banks of 2-8 site demonstrations, it must hold the base policy's success there and keep its mean
residual well inside its range.

The failure this guards against: a learner whose entropy term pays the critic for staying in an episode, whose
log-std sits at a bound that passes no gradient and whose mean drifts on an uninformed critic drove training success
from the base's to 0 within a few epochs while Q rose (``bench/site_learning.py`` writes the per-epoch record;
``bench/results/site_learning/README.md`` has the rows before and after). The test fails when the training success
of the second half of the run is below the base's success at the training sites less ``MARGIN`` points by more than
its 95% interval, or when the squashed mean's share of the range, |tanh(mean)| averaged over a batch, passes
``MEAN_FRACTION`` in any epoch.
"""
import json
import os

import numpy as np
import pytest

import envs
from envs import rollout
from efn_jax import config as config_lib
from efn_jax import experiment
from efn_jax.metrics import pooled_success

SUITE, TASK = "object", "red_cube_to_tray"
EPOCHS = 10  # the preset's run
MARGIN = 5.0  # points below the base's training-site success that training may fall (issue: never more than 5)
MEAN_FRACTION = 0.5
BASE_EPISODES = 256


@pytest.mark.slow  # ~20 minutes on 2 cores: the demonstrations, the epoch's compile, ten epochs, the base's rollout
def test_site_learner_holds_the_base_at_the_training_sites(tmp_path):
    config = config_lib.sites_cpu()
    t = config.train
    assert t.total_steps == t.num_envs * t.steps_per_epoch * EPOCHS
    spec = envs.spec(SUITE, TASK, sites=envs.TRAIN_SITES)
    result = experiment.train(config, spec, str(tmp_path / "run"), bank_dir=str(tmp_path / "bank"),
                              log=lambda *_: None)
    assert result.status == "done", result.message
    with open(tmp_path / "run" / "metrics.jsonl") as f:
        epochs = [json.loads(line) for line in f]
    late = pooled_success(epochs, len(epochs) - len(epochs) // 2)
    base = rollout.base_outcomes(envs.make(f"{SUITE}/{TASK}", sites=envs.TRAIN_SITES), BASE_EPISODES, 128, seed=7)
    base_success = 100.0 * float(np.mean(base["success"]))
    record = [(m["epoch"], round(m["success_rate"], 3), round(m.get("mean_abs", 0.0), 3)) for m in epochs]
    assert late["ci_high"] >= base_success - MARGIN, (
        f"training success {late['success']:.1f}% in the second half (95% upper bound {late['ci_high']:.1f}%) is below the "
        f"base's {base_success:.1f}% at the training sites less {MARGIN} points; (epoch, success, mean) {record}")
    assert max(m["mean_abs"] for m in epochs) <= MEAN_FRACTION, f"the mean residual drifted: {record}"
    assert os.path.exists(tmp_path / "run" / "policy" / "config.json")
