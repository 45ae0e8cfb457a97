"""Frozen evaluation with live bank growth (efn_jax.memory.growth, efn_jax.evaluation.pipeline, eval.py) on the real MJX spatial
suite, CPU.

One module fixture builds a smoke "run directory" (untrained smoke-preset EFN, ResAct, R2A and GC-TTT actors
exported with an offline bank of 8 real base-policy rollouts) and compiles the one rollout program every method
shares; a second
runs ``efn_jax.evaluation.pipeline.evaluate`` (what eval.py calls) on it with the same shapes, which finds that program in
the persistent compilation cache (tests/conftest.py). Episodes are cut at ``HORIZON`` decisions: every MJX
rollout costs its length in CPU time. eval.py itself runs in subprocesses: one-line errors here, the whole
evaluation under ``-m slow``.
"""
import dataclasses
import functools
import json
import os
import shutil
import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from efn_jax import config as config_lib
from efn_jax import learners
from efn_jax.errors import UsageError
from efn_jax.evaluation import evaluator, live_growth, report
from efn_jax.evaluation import pipeline
from efn_jax.learners import gcttt
from efn_jax.learning import controllers, networks
from efn_jax.learning.act import act
from efn_jax.memory import bank as bank_lib
from efn_jax.memory import growth
from efn_jax.memory.keys import mean_max_key
from efn_jax.metrics import pooled_success, summarize, wilson_interval
from efn_jax.retrieval.retrieval import candidate_scores
from efn_jax.retrieval.similarity import sinkhorn_similarity
from efn_jax.running import runs
from efn_jax.running.checkpoint import export_policy, load_policy
from scripts import load_script

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUITE = "spatial"
HORIZON = 25  # spatial's successful base episodes take ~23 decisions on average
E = 8  # envs per wave, in the fixture and in the end-to-end run (same compiled program)
VOLS = (2, 4)  # the end-to-end run's --vol; the starting bank has room for max(VOLS) per task
CFG = config_lib.smoke()
RESACT_CFG = config_lib.with_learner(CFG, "resact")  # App. B.4's inputs: with l and f_prop
BASELINE_CFGS = {"resact": RESACT_CFG, "r2a": config_lib.with_learner(CFG, "r2a"),
                 "gcttt": config_lib.with_learner(CFG, "gcttt")}
TASK_IDS = list(envs.tasks.task_ids(SUITE))



def _write_run(run_dir, cfg, params, bank):
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(dict(suite=SUITE, tasks=None, env_version=envs.ENV_VERSION, config=config_lib.to_dict(cfg)), f)
    export_policy(os.path.join(run_dir, "policy"), params, cfg, bank)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base_dir = tmp_path_factory.mktemp("eval_runs")
    spec = envs.spec(SUITE, horizon=HORIZON)
    env, policy, horizon = spec.make_env(E), spec.policy, spec.horizon
    s = CFG.shapes
    efn_params = networks.init_actor(CFG, jax.random.key(0))
    actors = {name: networks.init_actor(c, jax.random.key(i + 1), learners.get(name).networks_memory(c))
              for i, (name, c) in enumerate(BASELINE_CFGS.items())}
    # the program is compiled for the starting bank's shapes: E offline rollouts + max(VOLS) per task; GC-TTT's replay
    # D is a bank of the offline bank's shapes (its export below)
    placeholder = bank_lib.create((E + max(VOLS) * len(TASK_IDS)) * horizon, s.token_shape, s.action_shape,
                                  s.instruction_dim, E + max(VOLS) * len(TASK_IDS), num_tasks=len(envs.tasks.TASKS))
    empty = bank_lib.create(E * horizon, s.token_shape, s.action_shape, s.instruction_dim, E,
                            num_tasks=len(envs.tasks.TASKS))
    baselines = {name: evaluator.Baseline(c, actors[name], empty if name == "gcttt" else None)
                 for name, c in BASELINE_CFGS.items()}
    ev = evaluator.Evaluator(env, policy, CFG, efn_params, E, horizon, baselines=baselines)
    wave = ev.rollout(placeholder, efn_params, ev.baseline_args, jnp.int32(evaluator.BRANCH["base"]),
                      jax.random.key(42))
    offline, _, _, _ = ev.grow_fn("all", "env", 0.9)(jax.tree.map(jnp.copy, empty), wave)  # (it donates its bank)
    assert int(bank_lib.num_rollouts(offline)) == E
    _write_run(str(base_dir / "efn-spatial"), CFG, efn_params, offline)
    for name, c in BASELINE_CFGS.items():
        _write_run(str(base_dir / f"{name}-spatial"), c, actors[name], offline)
    main = load_policy(str(base_dir / "efn-spatial" / "policy"))
    resact = load_policy(str(base_dir / "resact-spatial" / "policy"))
    start = growth.starting_bank(main.bank, max_vol=max(VOLS), num_suite_tasks=len(TASK_IDS), slot_len=horizon)
    # evaluate with the loaded parameters, as eval.py does (they are arguments of the compiled program)
    ev.efn_params = main.params
    for name in BASELINE_CFGS:
        loaded = load_policy(str(base_dir / f"{name}-spatial" / "policy"))
        ev.baselines[name] = evaluator.Baseline(loaded.config, loaded.params, loaded.bank)
    rng = jax.random.key(7)
    knn = ev.run("knn_rag", start, rng, task_ids=TASK_IDS, episodes_per_task=1, vol=max(VOLS), keep_first_wave=True,
                 max_waves=1)
    efn = ev.run("efn", start, rng, task_ids=TASK_IDS, episodes_per_task=1, vol=min(VOLS), warmup_waves=1,
                 max_waves=1)
    return dict(base_dir=base_dir, spec=spec, env=env, policy=policy, horizon=horizon, evaluator=ev, wave=wave,
                offline=offline, main=main, resact=resact, start=start, knn=knn, efn=efn, rng=rng)


# ----------------------------------------------------------------------------------------------- the bank


def test_starting_bank_copies_the_offline_rollouts_with_room_for_growth(setup):
    offline, start = setup["main"].bank, setup["start"]
    assert start.vol is None and start.retention == "shortest_success"
    assert start.max_rollouts == E + max(VOLS) * len(TASK_IDS) and start.slot_len == setup["horizon"]
    assert int(bank_lib.num_rollouts(start)) == int(bank_lib.num_rollouts(offline)) == E
    np.testing.assert_array_equal(bank_lib.task_counts(start), bank_lib.task_counts(offline))
    assert int(bank_lib.num_rows(start)) == int(bank_lib.num_rows(offline))
    slots_o, len_o = bank_lib.stored_rollouts(offline)
    slots_s, len_s = bank_lib.stored_rollouts(start)
    np.testing.assert_array_equal(len_o, len_s)
    host = lambda b: (np.asarray(b.tokens), np.asarray(b.actions), np.asarray(b.rollout_instruction))
    (tok_o, act_o, ins_o), (tok_s, act_s, ins_s) = host(offline), host(start)
    for so, ss, n in zip(slots_o, slots_s, len_o):
        ro, rs = so * offline.slot_len, ss * start.slot_len
        np.testing.assert_array_equal(tok_o[ro:ro + n], tok_s[rs:rs + n])
        np.testing.assert_array_equal(act_o[ro:ro + n], act_s[rs:rs + n])
        np.testing.assert_array_equal(ins_o[so], ins_s[ss])
    assert growth.with_vol(start, 3).vol == 3 and growth.with_vol(start, 3).keys is start.keys


def test_gcttt_adapts_each_env_before_its_episode(setup):
    """GC-TTT on the real suite: before a wave's episodes, every env's output head is adapted on the replay D (its
    checkpoint's bank) from its own first frame and goal (the rollout's ``prepare``); the pre-trained weights, which
    the next wave starts from, are not touched."""
    ev, policy = setup["evaluator"], setup["policy"]
    gc = ev.baselines["gcttt"]
    before = jax.tree.map(np.array, gc.params)
    prepare = gcttt.prepare(policy, gc.config, gc.params, gcttt.replay(gc.bank, gc.config.sac.gamma))
    wave = setup["wave"]  # the first frames of a real wave, as the rollout's prepare sees them after its reset
    adapt = jax.jit(lambda obs, task_id, memory: prepare(SimpleNamespace(obs=obs, info=dict(task_id=task_id)), memory,
                                                         jax.random.key(0)))
    heads = adapt(wave.tokens[:, 0], wave.task_id, gcttt.pretrained_heads(gc.params, E))
    pre = gcttt.head(gc.params)
    for name in networks.HEAD_LAYERS:
        got, want = np.asarray(heads[name]["kernel"]), np.asarray(pre[name]["kernel"])
        assert got.shape == (E,) + want.shape
        assert all(not np.allclose(got[e], want) for e in range(E)), name
    assert any(not np.allclose(heads["mean"]["kernel"][0], heads["mean"]["kernel"][e])
               for e in range(1, E))
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(gc.params)):
        np.testing.assert_array_equal(a, np.asarray(b))


def _rollouts(bank, task):
    """Host list of (inserted, success, length) of the task's stored rollouts."""
    valid = np.asarray(bank.rollout_valid) & (np.asarray(bank.rollout_task) == task)
    return sorted(zip(np.asarray(bank.rollout_inserted)[valid], np.asarray(bank.rollout_success)[valid],
                      np.asarray(bank.rollout_length)[valid]))


def _offers(bank, wave, admitted_mask):
    """What each task was offered, in order: existing rollouts first, then the admitted-mask episodes."""
    out = {}
    for t in TASK_IDS:
        out[t] = [(bool(s), int(n)) for _, s, n in _rollouts(bank, t)]
    for e in range(E):
        if admitted_mask[e]:
            out[int(wave.task_id[e])].append((bool(wave.success[e]), int(wave.steps[e])))
    return out


def test_growth_admits_only_successes_and_stores_them(setup):
    start, wave, ev = setup["start"], setup["wave"], setup["evaluator"]
    success, finished = np.asarray(wave.success), np.asarray(wave.finished)
    assert success.any() and (~success).any(), "the wave should mix successes and failures"
    bank, offered, admitted, _ = ev.grow_fn("success", "env", 0.9)(growth.with_vol(jax.tree.map(jnp.copy, start), 100),
                                                                  wave)
    offered, admitted = np.asarray(offered), np.asarray(admitted)
    np.testing.assert_array_equal(offered, success & finished)
    np.testing.assert_array_equal(admitted, success & finished)  # under the cap every success fits
    assert int(bank_lib.num_rollouts(bank)) == E + int(success.sum())
    new = np.asarray(bank.rollout_valid) & (np.asarray(bank.rollout_inserted) >= E)
    assert np.all(np.asarray(bank.rollout_success)[new])
    # the stored steps of each admitted rollout are its recorded frames and base actions
    slots = np.flatnonzero(new)
    order = slots[np.argsort(np.asarray(bank.rollout_inserted)[slots])]
    for slot, e in zip(order, np.flatnonzero(admitted)):
        n = int(wave.steps[e])
        assert int(bank.rollout_length[slot]) == n and int(bank.rollout_task[slot]) == int(wave.task_id[e])
        rows = slot * bank.slot_len + np.arange(n)
        np.testing.assert_array_equal(np.asarray(bank.tokens)[rows], np.asarray(wave.tokens)[e, :n])
        np.testing.assert_array_equal(np.asarray(bank.actions)[rows], np.asarray(wave.base_actions)[e, :n])
        np.testing.assert_array_equal(np.asarray(bank.executed)[rows], np.asarray(wave.executed)[e, :n])
        assert int(bank.rollout_site[slot]) == 0  # a fixed scene: every episode at site 0


def test_growth_stores_the_executed_actions_beside_the_base_actions(setup):
    """A wave whose controller corrected the base action: the bank keeps both, a^(0) and a_t = a^(0) + Delta a."""
    start, wave, ev = setup["start"], setup["wave"], setup["evaluator"]
    np.testing.assert_array_equal(np.asarray(wave.executed), np.asarray(wave.base_actions))  # the base controller
    corrected = wave._replace(executed=wave.executed + 0.25)
    bank, _, admitted, _ = ev.grow_fn("all", "env", 0.9)(growth.with_vol(jax.tree.map(jnp.copy, start), 100),
                                                         corrected)
    new = np.asarray(bank.rollout_valid) & (np.asarray(bank.rollout_inserted) >= E)
    slots = np.flatnonzero(new)
    order = slots[np.argsort(np.asarray(bank.rollout_inserted)[slots])]
    assert len(order) == int(np.asarray(admitted).sum()) > 0
    for slot, e in zip(order, np.flatnonzero(np.asarray(admitted))):
        rows = slot * bank.slot_len + np.arange(int(wave.steps[e]))
        np.testing.assert_array_equal(np.asarray(bank.actions)[rows], np.asarray(wave.base_actions)[e, :len(rows)])
        np.testing.assert_array_equal(np.asarray(bank.executed)[rows], np.asarray(corrected.executed)[e, :len(rows)])


def test_starting_bank_keeps_the_first_rollouts_of_each_task_in_the_same_shape(setup):
    main, start = setup["main"], setup["start"]
    one = growth.starting_bank(main.bank, max_vol=max(VOLS), num_suite_tasks=len(TASK_IDS), slot_len=HORIZON,
                               per_task=1)
    assert jax.tree.map(np.shape, one) == jax.tree.map(np.shape, start)  # one compiled rollout serves both
    slots, _ = bank_lib.stored_rollouts(main.bank)
    tasks = np.asarray(main.bank.rollout_task)[slots]
    first = [slots[np.flatnonzero(tasks == t)[0]] for t in dict.fromkeys(tasks)]  # the first of each, in order
    kept = np.flatnonzero(np.asarray(one.rollout_valid))
    assert len(kept) == len(first)
    np.testing.assert_array_equal(np.asarray(one.rollout_task)[kept], np.asarray(main.bank.rollout_task)[first])
    for slot, src in zip(kept, first):
        n = int(main.bank.rollout_length[src])
        np.testing.assert_array_equal(np.asarray(one.tokens)[slot * one.slot_len + np.arange(n)],
                                      np.asarray(main.bank.tokens)[src * main.bank.slot_len + np.arange(n)])
    none = growth.starting_bank(main.bank, max_vol=max(VOLS), num_suite_tasks=len(TASK_IDS), slot_len=HORIZON,
                                per_task=0)
    assert int(bank_lib.num_rollouts(none)) == 0


@pytest.mark.slow  # three more waves of the rollout
def test_volume_curve_at_no_experience_is_the_base_policy(setup):
    """V = 0: every EFN decision falls back to the base action, so EFN's episodes are the base policy's."""
    from tqdm import tqdm

    ev, rng = setup["evaluator"], setup["rng"]
    settings = pipeline.EvalSettings(methods=("base", "efn"), vol=VOLS, episodes_per_task=1, volume_curve=(0, 1))
    spec = setup["spec"]
    curve = pipeline._volume_curve(ev, setup["main"].bank, spec, settings, rng, tqdm(disable=True))
    # the base policy's row at every V (it reads no bank), next to EFN's
    assert [(p["method"], p["rollouts"]) for p in curve] == [("base", 0), ("efn", 0), ("base", 1), ("efn", 1)]
    points = [p for p in curve if p["method"] == "efn"]
    offline = setup["main"].bank
    tasks = set(np.asarray(offline.rollout_task)[bank_lib.stored_rollouts(offline)[0]])
    assert points[0]["stored"] == 0 and points[1]["stored"] == len(tasks)  # one of each task (one site)
    base = ev.run("base", setup["start"], rng, task_ids=TASK_IDS, episodes_per_task=1)
    assert points[0]["summary"] == report.summarize_run(base, TASK_IDS, spec.task_names)["summary"]
    assert curve[0]["summary"] == curve[2]["summary"] == points[0]["summary"]


def test_all_rollouts_mode_admits_everything(setup):
    start, wave, ev = setup["start"], setup["wave"], setup["evaluator"]
    bank, offered, admitted, _ = ev.grow_fn("all", "env", 0.9)(growth.with_vol(jax.tree.map(jnp.copy, start), 100),
                                                              wave)
    assert np.all(np.asarray(offered)) and np.all(np.asarray(admitted))
    assert int(bank_lib.num_rollouts(bank)) == 2 * E
    new = np.asarray(bank.rollout_valid) & (np.asarray(bank.rollout_inserted) >= E)
    assert (~np.asarray(bank.rollout_success)[new]).any()  # failures are stored too, flagged as failed


@pytest.mark.parametrize("retention", ["shortest_success", "fifo"])
def test_growth_respects_the_cap_and_the_retention_rule(setup, retention):
    start, wave = setup["start"], setup["wave"]
    bank = growth.with_vol(jax.tree.map(jnp.copy, start), 1).replace(retention=retention)
    success, task, steps = np.asarray(wave.success), np.asarray(wave.task_id), np.asarray(wave.steps)
    # what each task holds, then what it is offered (the same wave twice), in order
    sequence = {t: [(bool(s), int(n)) for _, s, n in _rollouts(bank, t)] for t in TASK_IDS}
    held = {t: len(v) for t, v in sequence.items()}
    for _ in range(2):
        for e in np.flatnonzero(success):
            sequence[int(task[e])].append((True, int(steps[e])))
    grow = live_growth.make_grow(setup["policy"], "success", "env")
    for _ in range(2):
        bank, _, _, _ = grow(bank, wave)
    for t in TASK_IDS:
        stored = [(bool(s), int(n)) for _, s, n in _rollouts(bank, t)]  # in insertion order
        # cap 1 per task: a task already above it (offline) keeps its count, replacing one for one
        n = min(max(1, held[t]), len(sequence[t]))
        assert len(stored) == n
        if retention == "fifo":  # the newest survive
            assert stored == sequence[t][len(sequence[t]) - n:]
        else:  # keep-shortest-successful: the best n (successful first, then shortest)
            best = sorted(sequence[t], key=lambda x: (not x[0], x[1]))[:n]
            assert sorted(stored) == sorted(best)


def test_live_growth_warms_up_then_scores_under_the_cap(setup):
    efn, knn, start = setup["efn"], setup["knn"], setup["start"]
    assert [c["warmup"] for c in efn.curve] == [True, False] and efn.waves == 1 and len(efn.success) == E
    assert efn.curve[0]["stored_rollouts"] == E
    assert efn.curve[1]["stored_rollouts"] >= efn.curve[0]["stored_rollouts"]
    assert efn.curve[1]["stored_rollouts"] - E <= efn.curve[0]["admitted"] <= efn.curve[0]["offered"]
    # scored waves see the same resets whatever the warm-up (the kNN run had none)
    np.testing.assert_array_equal(efn.task_id, np.asarray(knn.first_wave.task_id))
    counts = growth.suite_counts(efn.bank, TASK_IDS)
    assert np.all(counts <= np.maximum(min(VOLS), growth.suite_counts(start, TASK_IDS)))
    new = np.asarray(efn.bank.rollout_valid) & (np.asarray(efn.bank.rollout_inserted) >= E)
    assert np.all(np.asarray(efn.bank.rollout_success)[new])
    # the shared starting bank is untouched
    assert int(bank_lib.num_rollouts(start)) == E and start.vol is None


def test_a_low_temperature_retrieval_sample_is_the_argmax(setup):
    start, wave, policy, main = setup["start"], setup["wave"], setup["policy"], setup["main"]
    tokens, base = wave.tokens[:, 3], wave.base_actions[:, 3]
    instr = jax.vmap(policy.instruction)(wave.task_id)
    fn = jax.jit(act, static_argnames=("config", "deterministic", "retrieval_temperature"))
    ref, info = fn(main.params, start, tokens, base, instr, jax.random.key(0), config=main.config)
    assert bool(jnp.all(info.valid))
    cold, cold_info = fn(main.params, start, tokens, base, instr, jax.random.key(1), config=main.config,
                         retrieval_temperature=1e-6)
    np.testing.assert_array_equal(np.asarray(cold_info.row), np.asarray(info.row))
    np.testing.assert_allclose(np.asarray(cold), np.asarray(ref), atol=1e-6)


# ----------------------------------------------------------------------------------------------- kNN-RAG


def test_knn_rag_executes_exactly_the_stored_action_of_the_nearest_row(setup):
    knn, start, policy = setup["knn"], setup["start"], setup["policy"]
    eps = knn.first_wave
    info = jax.tree.map(np.asarray, eps.info)
    steps = np.asarray(eps.steps)
    live = np.arange(info.valid.shape[0])[:, None] < steps[None, :]  # [T, E] decisions of the first episode
    assert info.valid[live].all()  # the bank has candidates for every task's instruction
    actions = np.asarray(start.actions)
    np.testing.assert_array_equal(info.executed[live], actions[info.row[live]])  # bitwise: copied, not decoded
    # the row is the nearest by cosine among the instruction filter's rollouts (App. B.4: no efficiency prior)
    tokens, task = np.asarray(eps.tokens), np.asarray(eps.task_id)
    t_idx, e_idx = np.nonzero(live)
    cosine_only = dataclasses.replace(CFG.retrieval, use_efficiency_prior=False)
    scores_of = jax.jit(lambda b, f, l: candidate_scores(b, mean_max_key(f), l, cosine_only))
    for i in np.linspace(0, len(t_idx) - 1, 6).astype(int):
        t, e = t_idx[i], e_idx[i]
        scores = scores_of(start, tokens[e, t], policy.instruction(int(task[e])))
        assert float(scores[int(info.row[t, e])]) >= float(jnp.max(scores)) - 1e-5


def test_knn_rag_falls_back_to_the_base_action_without_candidates(setup):
    wave, policy = setup["wave"], setup["policy"]
    s = CFG.shapes
    empty = bank_lib.create(4 * 10, s.token_shape, s.action_shape, s.instruction_dim, 4, num_tasks=16)
    tokens, base = wave.tokens[:, 0], wave.base_actions[:, 0]
    instr = jax.vmap(policy.instruction)(wave.task_id)
    knn = jax.jit(controllers.knn_rag_action, static_argnames="config")
    executed, found = knn(empty, tokens, base, instr, jax.random.key(0), config=CFG.retrieval)
    assert not bool(jnp.any(found.valid))
    np.testing.assert_array_equal(np.asarray(executed), np.asarray(base))


# ----------------------------------------------------------------------------------------------- metrics


def test_wilson_interval_and_success_conditioned_steps_by_hand():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 10)[0] == pytest.approx(0.0) and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)  # 3.8416 / 13.8416
    m = summarize([True, False, True, True, False], [10, 50, 20, 30, 50])
    assert m["episodes"] == 5 and m["successes"] == 3 and m["success"] == pytest.approx(60.0)
    assert m["steps"] == pytest.approx(20.0)  # failures' steps are excluded
    m = summarize([True, True], [12, 40], finished=[True, False])  # an unfinished "success" does not count
    assert m["successes"] == 1 and m["steps"] == 12.0
    assert np.isnan(summarize([False], [50])["steps"])


def test_pooled_training_success_sums_the_last_epochs_episodes():
    epochs = [dict(episodes=10, success_rate=0.9), dict(episodes=20, success_rate=0.25), dict(episodes=30, success_rate=0.1)]
    late = pooled_success(epochs, 2)  # 5 + 3 successes of 50 episodes
    lo, hi = wilson_interval(8, 50)
    assert late["episodes"] == 50 and late["successes"] == 8 and late["epochs"] == 2
    assert late["success"] == pytest.approx(16.0) and late["ci_low"] == pytest.approx(100 * lo)
    assert late["ci_high"] == pytest.approx(100 * hi)


def test_per_task_summary_and_table_cells():
    run = evaluator.MethodRun(success=np.array([True, False, True, True]), steps=np.array([10, 50, 30, 20]),
                               finished=np.ones(4, bool), task_id=np.array([0, 0, 1, 1]), curve=[])
    s = report.summarize_run(run, [0, 1], ["a", "b"])
    assert s["per_task"]["a"]["success"] == 50.0 and s["per_task"]["a"]["steps"] == 10.0
    assert s["per_task"]["b"]["success"] == 100.0 and s["per_task"]["b"]["steps"] == 25.0
    assert s["summary"]["success"] == 75.0 and s["summary"]["steps"] == 20.0
    suites = {"spatial": dict(rows=["base"], methods={"base": dict(label="Base", **s)}),
              "object": dict(rows=["base"], methods={"base": dict(label="Base", **s)})}
    results = dict(suites=suites, average={"base": report.average(suites, "base")})
    tab = report.table(results)
    lo, hi = wilson_interval(3, 4)
    assert tab["columns"] == ["Spatial", "Object", "Average"]
    assert tab["rows"] == [["Base", f"75.0 [{100 * lo:.1f}, {100 * hi:.1f}]", "20.0",
                            f"75.0 [{100 * lo:.1f}, {100 * hi:.1f}]", "20.0", "75.0", "20.0"]]
    assert "| Base |" in report.format_markdown(tab) and "Spatial" in report.format_console(tab)
    # a skipped row, and a method present in one suite only (its average is marked incomplete)
    suites["spatial"]["rows"] = ["base", "resact", "efn_vol300"]
    suites["spatial"]["methods"]["resact"] = dict(label="+ResAct", skipped="no checkpoint at 'x'")
    suites["spatial"]["methods"]["efn_vol300"] = dict(label="+EFN (Vol=300)", **s)
    results["average"] = {k: report.average(suites, k) for k in ("base", "resact", "efn_vol300")}
    rows = report.table(results)["rows"]
    assert rows[1] == ["+ResAct", "skipped", "—", "—", "—", "—", "—"]
    assert rows[2][0] == "+EFN (Vol=300)" and rows[2][3:5] == ["—", "—"] and rows[2][5:] == ["75.0*", "20.0*"]
    # every suite scored, one without a success: the success average is whole, the steps average is marked
    none = report.summarize_run(evaluator.MethodRun(success=np.zeros(4, bool), steps=np.array([50, 50, 50, 50]),
                                                     finished=np.ones(4, bool), task_id=np.array([0, 0, 1, 1]),
                                                     curve=[]), [0, 1], ["a", "b"])
    suites["object"]["methods"]["knn_rag"] = dict(label="+kNN-RAG", **none)
    suites["spatial"]["methods"]["knn_rag"] = dict(label="+kNN-RAG", **s)
    suites["spatial"]["rows"].append("knn_rag")
    avg = report.average(suites, "knn_rag")
    assert avg["complete"] and not avg["steps_complete"] and avg["success"] == 37.5 and avg["steps"] == 20.0
    results["average"]["knn_rag"] = avg
    assert report.table(results)["rows"][3][5:] == ["37.5", "20.0*"]


def test_same_seed_gives_the_same_episodes_bank_and_table(setup):
    ev, start, first = setup["evaluator"], setup["start"], setup["knn"]
    again = ev.run("knn_rag", start, setup["rng"], task_ids=TASK_IDS, episodes_per_task=1, vol=max(VOLS),
                   keep_first_wave=True, max_waves=1)
    for k in ("success", "steps", "finished", "task_id"):
        np.testing.assert_array_equal(getattr(first, k), getattr(again, k))
    assert first.curve == again.curve
    for a, b in zip(jax.tree.leaves(first.bank), jax.tree.leaves(again.bank)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    names = [str(t) for t in TASK_IDS]

    def tab(run):
        suites = {SUITE: dict(rows=["efn"], methods={"efn": dict(label="EFN", **report.summarize_run(
            run, TASK_IDS, names))})}
        return report.format_markdown(report.table(dict(suites=suites, average={"efn": report.average(suites,
                                                                                                    "efn")})))

    assert tab(first) == tab(again)


# ----------------------------------------------------------------------------------------------- detector


def test_similarity_success_detector(setup):
    start, wave = setup["start"], setup["wave"]
    slots, lengths = bank_lib.stored_rollouts(start)
    ok = np.asarray(start.rollout_success)[slots]
    tasks = np.asarray(start.rollout_task)[slots]
    assert ok.any()
    slot, n, task = slots[ok][0], lengths[ok][0], int(tasks[ok][0])
    final = start.tokens[slot * start.slot_len + n - 1]
    self_sim = float(sinkhorn_similarity(final, final))
    without = [t for t in TASK_IDS if not np.any(ok & (tasks == t))]
    frames = jnp.stack([final, wave.tokens[0, 0]])
    ids = jnp.array([task, without[0] if without else task])
    success, best = jax.jit(live_growth.similarity_success)(start, frames, ids, self_sim - 1e-3)
    assert bool(success[0]) and float(best[0]) >= self_sim - 1e-5  # its own final frame is found
    if without:  # a task with no stored success cannot be detected
        assert not bool(success[1]) and float(best[1]) == 0.0
    success, _ = jax.jit(live_growth.similarity_success)(start, frames, ids, 1.01)
    assert not bool(jnp.any(success))  # nothing reaches an impossible threshold
    # growth with the detector: its verdict decides admission and is the stored success flag
    grow = setup["evaluator"].grow_fn("success", "similarity", 0.8)
    bank, offered, admitted, detected = grow(growth.with_vol(jax.tree.map(jnp.copy, start), 100), wave)
    detected, offered = np.asarray(detected), np.asarray(offered)
    np.testing.assert_array_equal(offered, detected & np.asarray(wave.finished))
    np.testing.assert_array_equal(np.asarray(admitted), offered)
    new = np.asarray(bank.rollout_valid) & (np.asarray(bank.rollout_inserted) >= E)
    assert int(new.sum()) == int(offered.sum()) and np.all(np.asarray(bank.rollout_success)[new])


# ----------------------------------------------------------------------------------------------- eval.py


def run_eval(*args, timeout=900):
    cmd = [sys.executable, os.path.join(ROOT, "eval.py"), *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_missing_checkpoint_is_a_one_line_error(tmp_path, capsys):
    assert load_script("eval_cli", "eval.py").main(["--checkpoint", str(tmp_path / "nope")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and errors[0].startswith("eval.py: error:") and "no checkpoint" in errors[0], errors
    with pytest.raises(UsageError, match="no checkpoint"):
        runs.plan_suites(str(tmp_path / "efn-{suite}"), None, envs.list_suites())


def test_mismatched_checkpoint_is_refused(setup, tmp_path):
    run, v = str(setup["base_dir"] / "efn-spatial"), envs.ENV_VERSION
    with pytest.raises(UsageError, match="trained on suite 'spatial'"):
        runs.plan_suites(run, ["object"], envs.list_suites(), env_version=v)
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    os.remove(broken / "policy" / "actor_params.npz")
    ((_, info),) = runs.plan_suites(str(broken), None, envs.list_suites(), env_version=v)
    with pytest.raises(UsageError, match="actor_params.npz"):
        runs.load_main(info, needs_retrieval=True)
    # a run trained on other envs (here: a config.json from before the version was recorded)
    older = tmp_path / "older"
    shutil.copytree(run, older)
    saved = json.loads((older / "config.json").read_text())
    del saved["env_version"]
    (older / "config.json").write_text(json.dumps(saved))
    with pytest.raises(UsageError, match=f"an env version that was not recorded; these envs are env version {v}"):
        runs.plan_suites(str(older), None, envs.list_suites(), env_version=v)
    # version 5 had no sites option: its runs read the fixed scene these envs still produce; 4 is refused
    for version, ok in ((5, True), (4, False)):
        saved["env_version"] = version
        (older / "config.json").write_text(json.dumps(saved))
        if ok:
            runs.plan_suites(str(older), None, envs.list_suites(), env_version=envs.READS_VERSIONS)
        else:
            with pytest.raises(UsageError, match=f"trained on env version 4; these envs are env version {v}"):
                runs.plan_suites(str(older), None, envs.list_suites(), env_version=envs.READS_VERSIONS)


def test_checkpoint_checks_in_process(setup, tmp_path):
    base_dir, v = setup["base_dir"], envs.ENV_VERSION
    # a baseline that is missing, or is not a --no_retrieval run, is skipped with a reason
    loaded, why = runs.load_baseline(str(tmp_path / "resact-{suite}"), SUITE, "resact", v)
    assert loaded is None and "no checkpoint" in why
    loaded, why = runs.load_baseline(str(base_dir / "efn-{suite}"), SUITE, "resact", v)
    assert loaded is None and "--no_retrieval" in why
    loaded, why = runs.load_baseline(str(base_dir / "resact-{suite}"), SUITE, "resact", v)
    assert why is None and loaded.config.method.learner == "resact"
    loaded, why = runs.load_baseline(str(base_dir / "resact-{suite}"), SUITE, "r2a", v)
    assert loaded is None and "--method r2a" in why
    # shapes that do not fit the suite's base policy
    other = CFG.replace(shapes=dict(token_dim=32))
    with pytest.raises(UsageError, match="tokens"):
        setup["spec"].check_shapes(other, "checkpoint x")
    with pytest.raises(UsageError, match="ResAct"):
        runs.load_main(dict(path="r", policy=str(base_dir / "resact-spatial" / "policy")), needs_retrieval=True)
    # the {suite} convention and the default output directory
    template = str(base_dir / "efn-{suite}")
    assert [s for s, _ in runs.plan_suites(template, None, envs.list_suites(), env_version=v)] == [SUITE]
    with pytest.raises(UsageError, match="unknown suite"):
        runs.plan_suites(template, ["kitchen"], envs.list_suites())
    assert runs.sibling_template(template, "resact") == str(base_dir / "resact-{suite}")
    assert runs.default_out("runs/efn-{suite}") == os.path.join("runs", "efn-all", "eval")
    assert report.method_rows(["base", "efn"], [300, 1000])[-1] == ("efn_vol1000", "efn", "+EFN (Vol=1000)", 1000)
    with pytest.raises(UsageError, match="unknown method"):
        pipeline.EvalSettings(methods=("base", "dagger"))
    assert pipeline.EvalSettings(methods=("efn", "base"), vol=(1000, 300)).methods == ("base", "efn")


@pytest.fixture(scope="module")
def evaluated(setup, tmp_path_factory):
    """The whole evaluation of eval.py, in process: every method on the fixture's run directory, 1 episode per
    task, one wave of E envs per method, plots."""
    out = tmp_path_factory.mktemp("eval_out")
    template = str(setup["base_dir"] / "efn-{suite}")
    plan = runs.plan_suites(template, [SUITE], envs.list_suites(), env_version=envs.ENV_VERSION)
    settings = pipeline.EvalSettings(vol=VOLS, episodes_per_task=1, wave_envs=E, seed=0)
    templates = {name: runs.sibling_template(template, name) for name in pipeline.BASELINES}
    results = pipeline.evaluate(functools.partial(envs.spec, horizon=HORIZON), plan, settings, str(out),
                                  suite_order=envs.list_suites(), baseline_templates=templates,
                                  env_version=envs.ENV_VERSION, command="python eval.py ...")
    return dict(out=out, results=results)


@pytest.mark.slow  # every method's wave and the plots (~45 s on 2 cores); the default suite checks the pieces
def test_evaluation_writes_table_json_and_plots(setup, evaluated, monkeypatch):
    out, results = evaluated["out"], evaluated["results"]
    assert json.loads((out / "results.json").read_text()) == report.jsonable(results)
    methods = results["suites"][SUITE]["methods"]
    assert list(methods) == ["base", "knn_rag", "resact", "r2a", "gcttt", "efn_vol2", "efn_vol4"]
    for key, m in methods.items():
        assert "skipped" not in m, (key, m)
        assert m["summary"]["episodes"] >= len(TASK_IDS) and all(t["episodes"] >= 1 for t in m["per_task"].values())
        assert 0.0 <= m["summary"]["success"] <= 100.0
    assert methods["knn_rag"]["vol"] == methods["r2a"]["vol"] == 4 and methods["efn_vol2"]["vol"] == 2
    assert "final_bank" in methods["r2a"] and "final_bank" not in methods["gcttt"]  # R2A grows its bank, GC-TTT not
    assert methods["efn_vol4"]["final_bank"]["rollouts"] >= E
    assert results["settings"]["vol"] == list(VOLS) and results["device"] == "cpu"
    md = (out / "results.md").read_text()
    assert "| Method | Spatial Succ. ↑ | Spatial Step ↓ | Average Succ. ↑ | Average Step ↓ |" in md
    assert [r[0] for r in results["table"]["rows"]] == ["Base", "+kNN-RAG", "+ResAct", "+R2A", "+GC-TTT",
                                                        "+EFN (Vol=2)", "+EFN (Vol=4)"]
    assert "Spatial" in report.format_console(results["table"])
    plots = results["suites"][SUITE]["plots"]
    assert set(plots) == {"growth", "reward", "topk", "residual_pca"}
    for rel in plots.values():
        png = out / rel
        assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    results_md = out / "RESULTS.md"
    monkeypatch.syspath_prepend(os.path.join(ROOT, "bench"))  # as when the script runs: its folder on sys.path
    assert _results_md().main(["--eval", str(out / "results.json"), "--train", str(setup["base_dir"] / "efn-spatial"),
                               "--out", str(results_md)]) == 0
    text = results_md.read_text()
    assert "| Method | Spatial Succ. ↑ | Spatial Step ↓ | Average Succ. ↑ | Average Step ↓ |" in text
    assert "not ours" in text and "| +EFN (Vol=1000) | 89.9 | 109.0 |" in text and "`efn_vol4`:" in text


@pytest.mark.slow  # eval.py compiles the full-horizon rollout (~2 min on a 2-core CPU)
def test_eval_py_end_to_end_writes_table_json_and_plots(setup, tmp_path):
    base_dir = setup["base_dir"]
    out = tmp_path / "out"
    proc = run_eval("--checkpoint", str(base_dir / "efn-{suite}"), "--suites", SUITE, "--vol",
                    ",".join(map(str, VOLS)), "--episodes_per_task", "1", "--wave_envs", str(E), "--seed", "0",
                    "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Spatial" in proc.stdout and "+EFN (Vol=4)" in proc.stdout and "+kNN-RAG" in proc.stdout
    results = json.loads((out / "results.json").read_text())
    assert list(results["suites"][SUITE]["methods"]) == ["base", "knn_rag", "resact", "r2a", "gcttt", "efn_vol2",
                                                         "efn_vol4"]
    assert set(results["suites"][SUITE]["plots"]) == {"growth", "reward", "topk", "residual_pca"}
    assert results["command"].startswith("python eval.py --checkpoint")


@pytest.mark.slow  # 3.5-4.5 min on a 2-core CPU (three eval.py processes, a second suite's compile)
def test_jobs_gives_the_table_of_one_process(setup, tmp_path):
    """Two suites in two worker processes give exactly the sequential results (the object run reuses the spatial
    checkpoint under another suite name: no object rows in its bank, so EFN falls back to the base action)."""
    base_dir = tmp_path / "runs"
    shutil.copytree(setup["base_dir"], base_dir)
    shutil.copytree(base_dir / "efn-spatial", base_dir / "efn-object")
    saved = json.loads((base_dir / "efn-object" / "config.json").read_text())
    (base_dir / "efn-object" / "config.json").write_text(json.dumps(dict(saved, suite="object")))
    common = ["--checkpoint", str(base_dir / "efn-{suite}"), "--suites", "spatial,object", "--methods", "base,efn",
              "--vol", "2", "--episodes_per_task", "1", "--wave_envs", str(E), "--no_plots"]
    results = {}
    for jobs in (1, 2):
        out = tmp_path / f"out{jobs}"
        proc = run_eval(*common, "--jobs", str(jobs), "--out", str(out), timeout=1500)
        assert proc.returncode == 0, proc.stderr[-3000:]
        results[jobs] = json.loads((out / "results.json").read_text())
        assert sorted(os.listdir(out)) == ["results.json", "results.md"]
    strip = lambda r: {s: {k: v for k, v in d.items() if k != "wall_s"} for s, d in r["suites"].items()}
    for r in results.values():
        for m in (m for s in r["suites"].values() for m in s["methods"].values()):
            m.pop("wall_s")
    assert list(results[2]["suites"]) == ["spatial", "object"]
    assert strip(results[2]) == strip(results[1]) and results[2]["table"] == results[1]["table"]


def _results_md():
    return load_script("results_md", "bench", "results_md.py")


def test_results_md_checks_the_bar_cell_by_cell():
    def summary(success, half, steps):
        return dict(summary=dict(success=success, ci_low=success - half, ci_high=success + half, steps=steps))

    def results(efn_long):
        suites = {"spatial": dict(methods=dict(base=summary(70.0, 3.0, 23.0), efn_vol300=summary(88.0, 2.0, 21.0))),
                  "long": dict(methods=dict(base=summary(51.0, 3.0, 55.0), efn_vol300=efn_long))}
        average = {k: dict(success=sum(s["methods"][k]["summary"]["success"] for s in suites.values()) / 2,
                           steps=sum(s["methods"][k]["summary"]["steps"] for s in suites.values()) / 2,
                           complete=True) for k in ("base", "efn_vol300")}
        return dict(suites=suites, average=average)

    bar = _results_md().check_bar(results(summary(72.0, 3.0, 49.0)))["efn_vol300"]
    assert bar["met"] and bar["suites"]["long"]["overlap_free"] and bar["average_gain"] == pytest.approx(19.5)
    # long +4 with half-widths 3: each half-width is cleared, the intervals overlap; the average gains 11 points
    bar = _results_md().check_bar(results(summary(55.0, 3.0, 49.0)))["efn_vol300"]
    assert bar["suites"]["long"]["beats"] and not bar["suites"]["long"]["overlap_free"] and bar["met"]
    # long +2: not above the base policy there, so the bar fails although the average gains 10 points
    bar = _results_md().check_bar(results(summary(53.0, 3.0, 49.0)))["efn_vol300"]
    assert not bar["suites"]["long"]["beats"] and bar["average_gain"] == pytest.approx(10.0) and not bar["met"]
    # more steps on average: not met
    bar = _results_md().check_bar(results(summary(72.0, 3.0, 70.0)))["efn_vol300"]
    assert bar["suites"]["long"]["beats"] and not bar["fewer_steps"] and not bar["met"]


def test_results_md_reads_the_paper_order_and_whether_the_caps_ever_bound():
    md = _results_md()

    def wave(stored, offered, admitted):
        return dict(stored_rollouts=stored, offered=offered, admitted=admitted, warmup=False)

    assert report.caps_never_bound([wave(64, 30, 30), wave(94, 28, 28), wave(122, 30, 12)])  # the last wave may hit it
    assert not report.caps_never_bound([wave(64, 30, 20), wave(84, 28, 28)])  # a refusal before the last wave
    assert not report.caps_never_bound([wave(64, 30, 30), wave(90, 28, 28)])  # 4 admitted rollouts replaced others
    curve_small = [wave(64, 30, 30), wave(94, 28, 28)]
    methods = dict(base={}, knn_rag={}, resact={},
                   efn_vol300=dict(vol=300, label="+EFN (Vol=300)", curve=curve_small,
                                   final_bank=dict(per_task={"a": 100, "b": 80})),
                   efn_vol1000=dict(vol=1000, label="+EFN (Vol=1000)", curve=curve_small,
                                    final_bank=dict(per_task={"a": 100, "b": 81})))
    average = {k: dict(success=s) for k, s in
               dict(base=60.0, knn_rag=62.0, resact=70.0, efn_vol300=80.0, efn_vol1000=79.0).items()}
    same_banks = {k: dict(m, final_bank=dict(per_task={"a": 100, "b": 80})) if k.startswith("efn") else m
                  for k, m in methods.items()}
    results = dict(suites={"spatial": dict(methods=methods), "long": dict(methods=same_banks)}, average=average)
    assert md.efn_keys_by_vol(results) == ["efn_vol300", "efn_vol1000"]
    order = {(o["hi"], o["lo"]): o["held"] for o in md.check_order(results)}
    # the two EFN rows are the same episodes (no cap bound a scored wave): their comparison was not run
    assert order == {("efn_vol1000", "efn_vol300"): None, ("efn_vol300", "resact"): True,
                     ("resact", "base"): True, ("base", "knn_rag"): False}
    (line,) = md.vol_lines(results)
    assert "identical episodes" in line and "64 → 94" in line and "Vol=1000 max 100" in line
    assert "only in the banks after the last wave, on spatial; on long those banks are the same too (" in line
    assert "differ nowhere" in md.vol_lines(dict(results, suites={"long": results["suites"]["long"]}))[0]
    methods["efn_vol300"] = dict(methods["efn_vol300"], curve=[wave(64, 30, 10), wave(74, 28, 28)])
    assert "took effect" in md.vol_lines(results)[0]
    assert {(o["hi"], o["lo"]): o["held"] for o in md.check_order(results)}[("efn_vol1000", "efn_vol300")] is False


# ----------------------------------------------------------------------------------------------- dependence
def test_dependence_variants_break_what_retrieval_returns(setup):
    from efn_jax.evaluation import dependence

    bank, spec = setup["main"].bank, setup["spec"]
    rows = np.flatnonzero(np.asarray(bank.valid))
    shuffled = dependence.permuted(bank, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(shuffled.keys), np.asarray(bank.keys))  # retrieval picks as before
    tokens, moved = np.asarray(bank.tokens)[rows], np.asarray(shuffled.tokens)[rows]
    assert not np.array_equal(tokens, moved)  # ... but hands over other steps' tokens and actions
    order = lambda x: x.reshape(len(rows), -1)[np.lexsort(x.reshape(len(rows), -1).T)]
    np.testing.assert_array_equal(order(moved), order(tokens))  # the same rows, shuffled
    np.testing.assert_array_equal(order(np.asarray(shuffled.actions)[rows]), order(np.asarray(bank.actions)[rows]))
    relabelled = dependence.other_task(bank, spec.task_ids, spec.policy.instruction)
    stored = np.asarray(bank.rollout_valid)
    was, now = np.asarray(bank.rollout_task)[stored], np.asarray(relabelled.rollout_task)[stored]
    ids = list(spec.task_ids)
    assert [ids[(ids.index(t) + 1) % len(ids)] for t in was] == list(now)
    np.testing.assert_array_equal(np.asarray(relabelled.rollout_instruction)[stored],
                                  np.asarray(jax.vmap(spec.policy.instruction)(jnp.asarray(now))))
    empty = dependence.emptied(bank)
    assert int(bank_lib.num_rows(empty)) == 0 and empty.capacity == bank.capacity


def test_retrieval_report_counts_the_true_task_of_what_was_retrieved():
    """``retrieval_sums``' "same task" compares the episode's task with the task the retrieved row's content comes
    from (``row_task``): a relabelled bank (the dependence table's other_task) cannot pass for the episode's own."""
    from types import SimpleNamespace

    from efn_jax.evaluation.evaluator import retrieval_quality, retrieval_sums

    bank = SimpleNamespace(slot_len=2, rollout_task=np.array([5, 6, 5]), rollout_success=np.array([True, True, False]))
    info = SimpleNamespace(row=np.array([[0, 2], [4, 3]]), valid=np.array([[True, True], [True, False]]),
                           relation=None)
    episodes = SimpleNamespace(info=info, steps=np.array([2, 2]), task_id=np.array([5, 6]))
    labelled = retrieval_quality(retrieval_sums(bank, episodes))
    assert labelled["retrieved"] == 75.0 and labelled["same_task"] == 100.0
    assert labelled["from_success"] == pytest.approx(200 / 3)
    truth = np.array([6, 6, 5, 5, 6, 6])  # what the rows really hold: each rollout relabelled from another task
    assert retrieval_quality(retrieval_sums(bank, episodes, truth))["same_task"] == 0.0


def test_current_frame_context_is_the_frame_and_its_base_action(setup):
    """The dependence table's current_frame row: the actor's retrieved slots hold F_t and a0_t."""
    from types import SimpleNamespace

    from efn_jax.learning.act import residual_of
    from efn_jax.learning.networks import Context

    main, wave = setup["main"], setup["wave"]
    tokens, base = wave.tokens[:, 2], wave.base_actions[:, 2]

    @jax.jit
    def both(t, b):
        got = controllers.efn_current_frame(None, main.config, main.params)(SimpleNamespace(obs=t), b, None, None)[0]
        return got, b + residual_of(main.params, Context(t, b, t, b), main.config)

    got, want = both(tokens, base)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


@pytest.mark.slow  # one more compile of the rollout (for the offline bank's shapes) and five variants' waves
def test_dependence_table_scores_every_variant_on_the_same_episodes(setup, tmp_path):
    from efn_jax.evaluation import dependence

    template = str(setup["base_dir"] / "efn-{suite}")
    plan = runs.plan_suites(template, [SUITE], envs.list_suites(), env_version=envs.ENV_VERSION)
    settings = pipeline.EvalSettings(episodes_per_task=1, wave_envs=E)
    results = dependence.evaluate(functools.partial(envs.spec, horizon=HORIZON), plan, settings, str(tmp_path),
                                  suite_order=envs.list_suites(), command="python eval.py --dependence")
    suite = results["suites"][SUITE]
    present = [v for v in dependence.VARIANTS if v != "other_site"]  # one fixed scene: no other site to relabel
    assert list(suite["variants"]) == present
    for v in suite["variants"].values():
        assert v["summary"]["episodes"] == E and v["waves"] == 1
    assert set(suite["real_beats"]) == set(present) - {"real"}
    quality = {name: v["retrieval"]["same_task"] for name, v in suite["variants"].items() if v.get("retrieval")}
    assert quality["other_task"] < quality["real"]  # measured against the episode's true task, not the relabelled one
    md = (tmp_path / "dependence.md").read_text()
    assert "| permuted |" in md and "| current_frame |" in md and "| other_site |" not in md
    assert json.loads((tmp_path / "dependence.json").read_text())["suites"][SUITE]["reads_retrieval"] in (True, False)


def test_eval_sites_flags_pick_the_site_range_or_say_why_not():
    cli = load_script("eval_cli", "eval.py")
    spec_of = lambda *flags: cli.make_spec(cli.parse_args(["--checkpoint", "x", *flags]))
    assert spec_of().keywords == dict(physics="jax")
    assert spec_of("--sites", "heldout").keywords["sites"] == envs.HELD_OUT_SITES
    assert spec_of("--sites", "heldout", "--site_count", "1").keywords["sites"] == (envs.HELD_OUT_SITES[0], 1)
    assert spec_of("--sites", "train", "--site_count", "3").keywords["sites"] == (envs.TRAIN_SITES[0], 3)
    with pytest.raises(UsageError, match="--site_count needs --sites"):
        spec_of("--site_count", "1")
    with pytest.raises(UsageError, match="--site_count must be in"):
        spec_of("--sites", "heldout", "--site_count", "99")
    args = cli.parse_args(["--checkpoint", "x", "--sites", "heldout", "--volume_curve", "4,0,2"])
    settings = cli.settings_from(args)
    assert settings.fresh_bank and settings.volume_curve == (0, 2, 4)
    with pytest.raises(UsageError, match="--volume_curve must be"):
        cli.settings_from(cli.parse_args(["--checkpoint", "x", "--volume_curve", "a,b"]))
