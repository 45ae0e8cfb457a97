"""The training pipeline's stages, each alone (``efn_jax.running``): the offline bank's plan and preparation, what a
run measures on its bank, the loop's sizes, the start lines and TensorBoard, config.json. No env is built."""
import json
import types

import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax import config as config_lib
from efn_jax.errors import UsageError
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.plan import BankPlan, plan_bank
from efn_jax.running import build, calibration, footprint, logs, offline, rundir

CFG = config_lib.smoke()


def fake_spec(tasks=3, sites=2, horizon=10, policy=None):
    return types.SimpleNamespace(task_ids=tuple(range(tasks)), num_task_ids=tasks, num_sites=sites, first_site=0,
                                 horizon=horizon, name="fake", identity=dict(suite="fake", env_version=0),
                                 check_shapes=lambda config, what: None, policy=policy)


def test_the_plan_of_a_base_bank_and_of_a_demonstration_bank():
    spec = fake_spec()
    base = plan_bank(CFG, spec)
    assert base == BankPlan(CFG.bank.rollouts_per_task * 3 * 2) and base.slots == base.envs_at_once == base.rollouts
    demos = plan_bank(CFG.replace(bank=dict(source="demos", demo_levels=(0, 2), grow=True, grow_cap=1)), spec)
    assert demos.demos == {(0, 0): 0, (1, 0): 0, (2, 0): 0, (0, 1): 2, (1, 1): 2, (2, 1): 2}
    assert (demos.rollouts, demos.room, demos.slots) == (6, 6, 12) and demos.envs_at_once == 64
    empty = plan_bank(CFG.replace(bank=dict(source="demos", demo_levels=(0,))), spec)
    assert (empty.rollouts, empty.slots, empty.envs_at_once) == (0, 1, 0)


def test_prepare_reads_the_bank_to_reuse_or_collects_and_saves_one(monkeypatch):
    """Once ``offline.check`` has said whether to reuse, ``prepare`` loads that bank or collects its plan and saves
    it; nothing else is written (config.json comes after, once the run has measured the bank)."""
    s, calls, spec = CFG.shapes, [], fake_spec()
    bank = bank_lib.create(4, s.token_shape, s.action_shape, s.instruction_dim, 2)
    monkeypatch.setattr(offline, "load", lambda config, bank_dir: calls.append("load") or bank)
    monkeypatch.setattr(offline, "collect", lambda config, spec, p: calls.append(p) or (bank, 0.5))
    monkeypatch.setattr(offline, "save", lambda *args: calls.append("save"))
    monkeypatch.setattr(offline, "require_candidates", lambda *args: None)
    for reuse, want in ((True, ["load"]), (False, [plan_bank(CFG, spec), "save"])):
        calls.clear()
        assert offline.prepare(CFG, spec, "dir", reuse, log=lambda line: None) == (bank, "dir")
        assert calls == want


def test_the_plan_a_run_computed_is_the_one_every_stage_reads(monkeypatch, tmp_path):
    """Given the bank's plan, the bank's check, its memory estimate and its collection read it and none computes it
    again (experiment.train computes it once: tests/test_training.py counts it)."""
    def planned_again(*args):
        raise AssertionError("the bank's plan was computed again")

    s, plan, collected = CFG.shapes, BankPlan(2), []
    bank = bank_lib.create(4, s.token_shape, s.action_shape, s.instruction_dim, 2)
    for module in (offline, footprint):
        monkeypatch.setattr(module, "plan_bank", planned_again)
    monkeypatch.setattr(offline, "collect", lambda config, spec, p: collected.append(p) or (bank, 0.5))
    monkeypatch.setattr(offline, "save", lambda *args: None)
    monkeypatch.setattr(offline, "require_candidates", lambda *args: None)
    spec = fake_spec()
    assert offline.check(CFG, spec, str(tmp_path / "bank"), plan) is False  # nothing there: to collect
    assert footprint.offline_bank_bytes(CFG, spec, plan)["rollouts"] == 2
    footprint.check_bank_fits(CFG, spec, available=10 ** 12, plan=plan)
    assert offline.prepare(CFG, spec, "dir", False, log=lambda line: None, plan=plan) == (bank, "dir")
    assert collected == [plan]


def test_calibration_leaves_a_config_that_measures_nothing():
    """Direct action bounds the whole latent action (gain 1) and no copy path: neither the bank nor the base
    policy is read, and the scale recorded is the bound itself."""
    config = CFG.replace(method=dict(direct_action=True, copy_path=False))
    got = calibration.calibrate(config, fake_spec(), bank=None, log=lambda line: None)
    assert got == config.replace(network=dict(residual_scale=config.network.residual_bound))


def test_the_residual_bound_becomes_a_latent_range_at_the_decoders_gain():
    """At the gain a linear codec states (the bank is not read), else at the Jacobian's measured on the bank's base
    actions; a bank without a step to measure it at is refused in one line."""
    bound, lines = CFG.network.residual_bound, []
    stated = fake_spec(policy=types.SimpleNamespace(control_gain=0.25, decode=None))
    assert calibration.derive_residual(CFG, stated, None, lines.append).network.residual_scale == bound / 0.25
    learned = fake_spec(policy=types.SimpleNamespace(decode=lambda z: 0.5 * z[..., :2]))  # 0.5 per latent unit
    s = CFG.shapes
    bank = types.SimpleNamespace(valid=np.array([True, False, True]), actions=np.ones((3,) + s.action_shape))
    derived = calibration.derive_residual(CFG, learned, bank, lines.append)
    assert derived.network.residual_scale == pytest.approx(bound / 0.5, rel=1e-6)
    assert len(lines) == 2 and all(line.startswith(f"residual: +-{bound:g} control units") for line in lines)
    with pytest.raises(UsageError, match="holds no step to measure the decoder's gain at"):
        calibration.derive_residual(CFG, learned, types.SimpleNamespace(valid=np.zeros(3, bool), actions=bank.actions))


def test_the_copy_distance_a_run_already_holds_is_kept():
    config = CFG.replace(method=dict(copy_path=True, copy_d95=0.25))
    assert calibration.derive_copy_distance(config, bank=None, log=None) is config


def test_the_loop_sizes_and_its_start_lines():
    t = CFG.train
    assert logs.epochs(CFG) == -(-t.total_steps // (t.num_envs * t.steps_per_epoch))
    assert build.chunk_length(CFG, 3) == min(3, t.steps_per_epoch)
    assert build.chunk_length(CFG, 10 ** 6) == t.steps_per_epoch
    lines = []
    logs.report_epochs(CFG, 5, lines.append)
    logs.report_groups(CFG, {"keys": jnp.zeros(4)}, "replicated", 1, lines.append)  # one group: no line
    assert lines == [f"train: {logs.epochs(CFG)} epochs of {t.steps_per_epoch} actor steps x {t.num_envs} envs, each "
                     "run in chunks of 5 steps (chunk_steps)"]
    assert isinstance(logs.tensorboard("unused", main=False), logs.NullWriter)


def test_settings_a_run_does_not_read_are_named():
    notes = logs.inapplicable_settings(CFG.replace(method=dict(reward_source="env", success_bonus=0.0)))
    assert any(note.startswith("reward.w_*") for note in notes)
    lines = []
    logs.report_unused(CFG.replace(method=dict(reward_source="env", success_bonus=0.0)), lines.append)
    assert lines and all(line.startswith("not used by this run: ") for line in lines)


def test_config_json_holds_the_identity_the_config_and_the_record(tmp_path):
    rundir.write_config(CFG, fake_spec(), str(tmp_path), dict(command="python train.py", device="cpu"))
    saved = json.loads((tmp_path / rundir.CONFIG).read_text())
    assert saved["suite"] == "fake" and saved["command"] == "python train.py" and saved["device"] == "cpu"
    assert config_lib.from_dict(saved["config"]) == CFG
