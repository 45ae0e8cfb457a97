"""The baselines of App. B.4 (R2A-style, GC-TTT-style, ResAct with its full inputs) and the ablation switches:
their configs, their pieces against NumPy references, and their wiring into the training loop's contexts and
rewards, on tiny shapes and a small synthetic bank (the real-MJX rollouts and epochs that run them are in
test_eval.py and test_training.py; whole trainings under ``-m slow`` at the end of this file).
"""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax import config as config_lib
from efn_jax.learners import gcttt, r2a
from efn_jax.learning import networks, reward as reward_lib, sac
from efn_jax.learning import residual as residual_lib
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.retrieval import candidate_scores

BASE = config_lib.smoke().replace(network=dict(width=16, num_heads=2, head_hidden=16),
                                  r2a=dict(neighbours=3, key_dim=8, hidden=8))
R2A = config_lib.with_learner(BASE, "r2a")
GCTTT = config_lib.with_learner(BASE, "gcttt").replace(gcttt=dict(top_m=6, keep_percent=50.0, steps=3))
RESACT = config_lib.with_learner(BASE, "resact")
S = BASE.shapes
R, T = 6, 5  # rollouts of the synthetic bank and steps per slot
TASKS = np.array([0, 0, 1, 1, 2, 2])
SUCCESS = np.array([True, False, True, True, False, True])
LENGTHS = np.array([5, 3, 4, 2, 5, 3])
SITES = np.array([0, 0, 0, 1, 1, 1])


def _instructions():
    e = np.random.default_rng(1).normal(size=(3, S.instruction_dim)).astype(np.float32)
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def bank():
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(R, T) + S.token_shape).astype(np.float32)
    actions = rng.normal(size=(R, T) + S.action_shape).astype(np.float32)
    executed = actions + rng.uniform(-0.3, 0.3, size=actions.shape).astype(np.float32)
    empty = bank_lib.create(R * T, S.token_shape, S.action_shape, S.instruction_dim, R, num_tasks=3)
    return jax.jit(bank_lib.append_rollouts)(empty, tokens, actions, _instructions()[TASKS], SUCCESS, TASKS, LENGTHS,
                                             executed=executed, sites=SITES)


@pytest.fixture(scope="module")
def host(bank):
    return jax.tree.map(np.asarray, bank)


def _ctx(cfg, n, seed=2, instruction=None):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(np.float32))
    instruction = jnp.asarray(_instructions()[np.arange(n) % 3]) if instruction is None else instruction
    return networks.Context(f(n, *S.token_shape), f(n, *S.action_shape), None, None, None, instruction)


# ----------------------------------------------------------------------------------------------- configs

def test_learners_and_ablations_are_config_switches():
    fast = config_lib.fast()
    resact = config_lib.with_learner(fast, "resact").method
    assert (resact.learner, resact.state_inputs, resact.reward_source, resact.use_retrieval) == \
        ("resact", True, "env", False)
    for name in ("r2a", "gcttt"):
        assert config_lib.with_learner(fast, name).method.reward_source == "env"  # no similarity terms
    old = config_lib.to_dict(fast)  # a config.json written before ``learner`` (a --no_retrieval run)
    old["method"] = {k: v for k, v in old["method"].items() if k not in ("learner", "state_inputs", "proprio_tokens")}
    old["method"]["use_retrieval"] = False
    assert config_lib.from_dict(old).method.learner == "resact"
    assert config_lib.from_dict(config_lib.to_dict(config_lib.with_learner(fast, "r2a"))).method.learner == "r2a"
    assert config_lib.override(fast, ["method.proprio_tokens=0,1"]).method.proprio_tokens == (0, 1)
    with pytest.raises(ValueError, match="state_inputs is a ResAct switch"):
        fast.replace(method=dict(state_inputs=True))
    with pytest.raises(ValueError, match="learner must be one of"):
        fast.replace(method=dict(learner="dqn"))
    # every ablation changes its own fields and nothing else
    flat = lambda c: {(s, k): v for s, d in config_lib.to_dict(c).items() if isinstance(d, dict) for k, v in d.items()}
    for name, changes in config_lib.ABLATIONS.items():
        differ = {key for key, v in flat(config_lib.ablate(fast, name)).items() if flat(fast)[key] != v}
        assert differ == {(s, k) for s, d in changes.items() for k in d}, name


def test_every_learner_trains_with_the_same_steps_per_env_step():
    """The equal-budget rule: under one preset every learner and ablation takes ``updates_per_step`` gradient steps
    of ``batch_size`` per actor step of ``num_envs`` envs, so the same ``--total_steps`` gives the same env steps and
    gradient steps (the training loop counts both the same way for every learner)."""
    fast = config_lib.fast()
    budget = lambda c: (c.sac.updates_per_step, c.sac.batch_size, c.train.num_envs, c.train.steps_per_epoch)
    configs = [config_lib.with_learner(fast, n) for n in config_lib.LEARNER_SETTINGS]
    configs += [config_lib.ablate(fast, n) for n in config_lib.ABLATIONS]
    assert {budget(c) for c in configs} == {budget(fast)}


def test_each_ablation_changes_what_it_removes(bank):
    fast = config_lib.fast()
    # w/o anti-idle: the lazy penalty is gone, the motion term stays
    s_next, s_cur, s_stay = jnp.asarray([0.9, 0.8]), jnp.asarray([0.9, 0.85]), jnp.asarray([0.95, 0.9])
    _, full = reward_lib.shaped_reward(s_next, s_cur, s_stay, fast.reward)
    _, cut = reward_lib.shaped_reward(s_next, s_cur, s_stay, config_lib.ablate(fast, "no_anti_idle").reward)
    assert float(jnp.min(full.lazy)) < 0 and np.all(np.asarray(cut.lazy) == 0)
    np.testing.assert_array_equal(cut.motion, full.motion)
    # w/o dense: the training reward is the env's; w/o success bonus: a success ends nothing under the dense reward
    dense, keep, success = jnp.asarray([0.3, -0.2]), jnp.asarray([True, False]), jnp.asarray([False, True])
    r_full, d_full, m_full = sac.episode_ends(fast, dense, keep, success)
    np.testing.assert_allclose(r_full, [0.3, fast.method.success_bonus])
    r_cut, d_cut, m_cut = sac.episode_ends(config_lib.ablate(fast, "no_success_bonus"), dense, keep, success)
    np.testing.assert_allclose(r_cut, dense)
    np.testing.assert_array_equal(m_cut, [1, 0])
    assert config_lib.ablate(fast, "no_dense").method.reward_source == "env"
    # w/o instruction filter / w/o efficiency prior: candidates from every task / scores without the prior
    query, instruction = bank.keys[0], jnp.asarray(_instructions()[0])
    scores = lambda c: np.asarray(jax.jit(candidate_scores, static_argnums=3)(bank, query, instruction, c.retrieval))
    narrow = fast.replace(retrieval=dict(top_n_rollouts=2))
    task_of_row = TASKS[np.arange(R * T) // T]
    assert set(task_of_row[np.isfinite(scores(narrow))]) == {0}
    assert set(task_of_row[np.isfinite(scores(config_lib.ablate(narrow, "no_instruction")))]) == {0, 1, 2}
    no_prior = scores(config_lib.ablate(fast, "no_efficiency"))
    ok = np.isfinite(no_prior)
    np.testing.assert_allclose(no_prior[ok], np.asarray(bank.keys)[ok] @ np.asarray(query), rtol=1e-5)
    assert not np.allclose(scores(fast)[ok], no_prior[ok])
    # w/o SAC: the squashed mean, no log-probability; direct action: no base action, the latent range
    mean = jnp.asarray(np.random.default_rng(3).normal(size=(2,) + S.action_shape), jnp.float32)
    det = config_lib.ablate(fast, "no_sac")
    residual, log_prob = sac.squash(det, (mean, jnp.zeros_like(mean)), jax.random.key(0))
    np.testing.assert_allclose(residual, residual_lib.scale(det) * np.tanh(np.asarray(mean)), rtol=1e-6)
    np.testing.assert_array_equal(log_prob, 0.0)
    direct = config_lib.ablate(fast, "direct_action")
    np.testing.assert_array_equal(networks.base_action(mean, direct), 0.0)
    assert residual_lib.scale(direct) == config_lib.DIRECT_ACTION_SCALE


# ----------------------------------------------------------------------------------------------- R2A

def test_r2a_memory_holds_each_row_state_action_and_reward(bank, host):
    mem = jax.tree.map(np.asarray, jax.jit(r2a.memory, static_argnums=1)(bank, R2A.method.proprio_tokens))
    rows = np.flatnonzero(host.valid)
    assert len(rows) == LENGTHS.sum() and np.array_equal(mem.valid, host.valid)
    idx = list(R2A.method.proprio_tokens)
    np.testing.assert_array_equal(mem.visual[rows, :S.token_dim], host.keys[rows])
    np.testing.assert_array_equal(mem.visual[rows, S.token_dim:], host.tokens[rows][:, idx].reshape(len(rows), -1))
    np.testing.assert_array_equal(mem.instructions[mem.slot[rows]], host.rollout_instruction[rows // T])
    np.testing.assert_array_equal(mem.actions[rows], host.executed[rows].reshape(len(rows), -1))
    last = [s * T + LENGTHS[s] - 1 for s in range(R)]
    np.testing.assert_array_equal(np.flatnonzero(mem.reward), [r for r, s in zip(last, SUCCESS) if s])
    np.testing.assert_array_equal(mem.site[rows], SITES[rows // T])


def _reference_context(params, visual, instruction, mem, k, site):
    """u_t in float64 NumPy from the module's parameters (App. B.4's equations)."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params["params"])
    mlp = p["key_mlp"]
    gelu = lambda x: np.asarray(jax.nn.gelu(jnp.asarray(x)), np.float64)
    f = lambda v, l: gelu(v @ mlp["visual"]["kernel"] + mlp["visual"]["bias"] + l @ mlp["instruction"]["kernel"]) \
        @ mlp["out"]["kernel"] + mlp["out"]["bias"]
    m = jax.tree.map(lambda x: np.asarray(x, np.float64), mem)
    q = f(visual, instruction)
    keys = f(m.visual, m.instructions[mem.slot])
    unit = lambda x: x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-6)
    cos = np.where(mem.valid & (mem.site == site), unit(keys) @ unit(q), -np.inf)
    rows = np.argsort(-cos, kind="stable")[:k]
    feats = np.concatenate([m.visual[rows], m.instructions[mem.slot[rows]], m.actions[rows], m.reward[rows, None]], -1)
    logits = (feats @ p["w_a"]["kernel"]) @ q / np.sqrt(q.shape[-1])
    alpha = np.exp(logits - logits.max())
    alpha /= alpha.sum()
    return alpha @ (feats @ p["w_v"]["kernel"]), rows


def test_r2a_context_is_cosine_knn_and_single_head_attention(bank):
    c = R2A.r2a
    module = r2a.RetrievalContext(c.neighbours, c.key_dim, c.hidden, 16)
    mem = r2a.memory(bank, R2A.method.proprio_tokens)
    tokens = jnp.asarray(np.random.default_rng(4).normal(size=(2,) + S.token_shape), jnp.float32)
    visual = r2a.visual_state(tokens, R2A.method.proprio_tokens)
    instruction = jnp.asarray(_instructions()[[0, 2]])
    site = jnp.asarray([0, 1], jnp.int32)
    loss = lambda p: jnp.sum(module.apply(p, visual, instruction, mem, site) ** 2)

    @jax.jit
    def run(key):  # one program: parameters, u_t at the queries' sites and at a site without rows, the gradient
        params = module.init(key, visual, instruction, mem, site)
        return (params, module.apply(params, visual, instruction, mem, site),
                module.apply(params, visual, instruction, mem, jnp.asarray([5, 5], jnp.int32)), jax.grad(loss)(params))

    params, u, nowhere, grads = run(jax.random.key(0))
    assert set(params["params"]) == {"key_mlp", "w_a", "w_v"}  # one MLP gives both keys and queries
    host_mem = jax.tree.map(np.asarray, mem)
    for e in range(2):
        want, rows = _reference_context(params, np.asarray(visual[e], np.float64), np.asarray(instruction[e]),
                                        host_mem, c.neighbours, int(site[e]))
        assert set(SITES[rows // T]) == {int(site[e])}
        np.testing.assert_allclose(np.asarray(u[e]), want, rtol=2e-4, atol=1e-5)
    np.testing.assert_array_equal(nowhere, 0.0)  # no row of the query's site: no context
    # the key/query MLP learns through the attention logits (the top-K choice passes no gradient)
    assert float(jnp.abs(grads["params"]["key_mlp"]["out"]["kernel"]).sum()) > 0


def _r2a_outputs(bank, critic: bool):
    """The R2A actor's means (or twin Q) on one context under the bank's rows and under rows with other actions
    and rewards, from freshly initialised parameters (one program)."""
    mem = r2a.memory(bank, R2A.method.proprio_tokens)
    other = mem._replace(actions=mem.actions[::-1], reward=1.0 - mem.reward)
    ctx = _ctx(R2A, 2)._replace(memory=mem)

    @jax.jit
    def outputs(key, ctx, other):
        if critic:
            params = networks.init_critic(R2A, key, r2a.zero_rows(R2A))
            f = lambda c: sac.q_values(R2A, params, c, jnp.zeros((2,) + S.action_shape))
        else:
            params = networks.init_actor(R2A, key, r2a.zero_rows(R2A))
            f = lambda c: networks.policy_distribution(R2A, params, c)[0]
        return f(ctx), f(ctx._replace(memory=other))

    return outputs(jax.random.key(0), ctx, other)


@pytest.mark.slow  # an actor's and a twin critic's compiles (~20 s); test_eval runs R2A's actor in its rollout
def test_r2a_networks_read_the_retrieval_context(bank):
    """The actor and both critics read u_t over the bank they are given: another bank's rows change their outputs."""
    mean, mean_other = _r2a_outputs(bank, critic=False)
    assert not np.allclose(mean, mean_other)
    q, q_other = _r2a_outputs(bank, critic=True)
    assert q.shape == (2, 2) and not np.allclose(q, q_other)


def test_r2a_trains_on_its_context_and_the_env_reward(bank):
    """The training loop recomputes u_t and u_{t+1} of a sampled batch from the epoch's bank rows and the episode's
    site (the contexts carry them to the networks), its replay keeps the site, and the reward is the env's alone."""
    from efn_jax.running.trainer import Trainer

    mem = r2a.memory(bank, R2A.method.proprio_tokens)
    ctx = _ctx(R2A, 2)
    policy = SimpleNamespace(instruction=lambda task: jnp.asarray(_instructions())[task])
    trainer = Trainer(R2A, None, policy)
    width = lambda t: t.replay_buffer._data_shape[1]
    assert width(trainer) == width(Trainer(BASE, None, policy)) + 1  # the episode's site, for u_t's retrieval
    zeros = lambda *shape: jnp.zeros(shape, jnp.float32)
    batch = sac.Transition(tokens=ctx.tokens, next_tokens=ctx.tokens[::-1], base_action=ctx.base_action,
                           next_base_action=ctx.base_action, residual=zeros(2, *S.action_shape),
                           prev_tokens=zeros(2, S.num_tokens, 0), prev_action=ctx.base_action, row=zeros(2),
                           next_row=zeros(2), reward=zeros(2), discount=zeros(2) + 1, mask=zeros(2) + 1,
                           success=zeros(2), task_id=jnp.asarray([0.0, 2.0]), site=jnp.asarray([1.0, 0.0]))
    c_t, c_next = trainer._batch_contexts(bank, batch, mem)
    for c in (c_t, c_next):
        assert c.memory is mem and c.ret_tokens is None
        np.testing.assert_array_equal(c.site, [1, 0])
        np.testing.assert_array_equal(c.instruction, _instructions()[[0, 2]])
    np.testing.assert_array_equal(c_next.tokens, batch.next_tokens)
    state = lambda obs, reward, done, success: SimpleNamespace(
        obs=obs, reward=jnp.asarray(reward), done=jnp.asarray(done), info=dict(last_success=jnp.asarray(success)))
    from efn_jax.retrieval.retrieval import Retrieved

    found = Retrieved(jnp.zeros(2, jnp.int32), jnp.ones(2, jnp.int32), None, None, None, None, jnp.zeros(2, bool))
    ec = SimpleNamespace(env_state=state(ctx.tokens, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), retrieved=found)
    ts = SimpleNamespace(reward_norm=None)  # the env reward needs no statistics
    reward, discount, mask, *_ = trainer._rewards(bank, ts, ec, state(ctx.tokens[::-1], [0.0, 1.0], [0.0, 1.0],
                                                                      [0.0, 1.0]), zeros(2, *S.action_shape))
    np.testing.assert_array_equal(reward, [0.0, 1.0])  # the env's sparse success, no similarity term
    np.testing.assert_array_equal(discount, [1.0, 0.0])
    np.testing.assert_array_equal(mask, [1.0, 1.0])  # ResAct-like: a step without a retrieved row is kept


@pytest.mark.slow  # an actor's compile (~10 s); test_eval runs this ResAct in its rollout
def test_fair_resact_reads_the_instruction_and_proprioception():
    frame_only = config_lib.smoke().replace(network=BASE.network, method=dict(learner="resact"))
    names = lambda c: set(networks.abstract_params(c)["actor"]["params"]) | set(
        networks.abstract_params(c)["critic"]["params"]["critics"])
    assert {"instruction_proj", "proprio_proj"} <= names(RESACT)
    assert not {"instruction_proj", "proprio_proj"} & names(frame_only)
    ctx = _ctx(RESACT, 2)
    ctx = ctx._replace(ret_tokens=ctx.tokens, ret_action=ctx.base_action)
    moved = ctx.tokens.at[:, RESACT.method.proprio_tokens[0]].add(1.0)  # only the gripper token moves

    @jax.jit
    def means(key, ctx):
        params = networks.init_actor(RESACT, key)
        actor = lambda c: networks.policy_distribution(RESACT, params, c)[0]
        return actor(ctx), actor(ctx._replace(instruction=ctx.instruction[::-1])), actor(ctx._replace(tokens=moved))

    mean, other_instruction, other_gripper = means(jax.random.key(0), ctx)
    assert not np.allclose(mean, other_instruction) and not np.allclose(mean, other_gripper)


# ----------------------------------------------------------------------------------------------- GC-TTT

def test_gcttt_replay_returns_and_selection(bank, host):
    gamma = 0.9
    d = jax.jit(gcttt.replay, static_argnums=1)(bank, gamma)
    rows = np.arange(R * T)
    want = np.where(SUCCESS, gamma ** (LENGTHS - 1.0), 0.0)[rows // T] * host.valid
    np.testing.assert_allclose(d.returns, want, rtol=1e-6)
    np.testing.assert_array_equal(np.flatnonzero(d.reward), [s * T + LENGTHS[s] - 1 for s in range(R) if SUCCESS[s]])
    z0, goal = host.keys[7] + 0.1, _instructions()[1]
    lam = GCTTT.gcttt.lam
    unit = lambda x: x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-6)
    sim = unit(host.keys) @ unit(z0) + lam * (unit(host.rollout_instruction) @ unit(goal))[rows // T]
    sim = np.where(host.valid, sim, -np.inf)
    np.testing.assert_allclose(np.asarray(gcttt.relevance(d, z0, goal, lam))[host.valid], sim[host.valid], rtol=1e-5)
    picked, ok = jax.jit(gcttt.select, static_argnums=3)(d, jnp.asarray(z0), jnp.asarray(goal), GCTTT)
    relevant = np.argsort(-sim, kind="stable")[:GCTTT.gcttt.top_m]
    best = relevant[np.argsort(-want[relevant], kind="stable")[:GCTTT.gcttt.keep]]
    assert np.all(ok) and GCTTT.gcttt.keep == 3
    np.testing.assert_array_equal(np.sort(np.asarray(picked)), np.sort(best))


@pytest.mark.slow  # one program of ~13 s; test_eval adapts the real suite's envs before a wave
def test_gcttt_adaptation_clones_the_selected_residuals_on_the_head_alone(bank):
    cfg = GCTTT.replace(gcttt=dict(steps=25, lr=1e-2))
    d = gcttt.replay(bank, cfg.sac.gamma)
    goals = jnp.asarray(_instructions()[[0, 2]])
    tokens0 = d.tokens[jnp.asarray([0, 4 * T])]

    @jax.jit
    def run(key, d, tokens0, goals):
        """One program: the pre-trained actor, every env's adapted head, and env 0's D_good under both heads."""
        params = networks.init_actor(cfg, key)
        heads = gcttt.adapt_wave(cfg, params, d, tokens0, goals)
        rows, ok = gcttt.select(d, mean_max_key(tokens0[0]), goals[0], cfg)
        ctx = networks.Context(d.tokens[rows], d.base[rows], None, None, None,
                               jnp.broadcast_to(goals[0], (rows.shape[0], S.instruction_dim)))
        feats = networks.policy_features(cfg, params, ctx)
        target = d.executed[rows] - d.base[rows]
        first = jax.tree.map(lambda x: x[0], heads)
        out = dict(heads=heads, actor=networks.policy_distribution(cfg, params, ctx)[0],
                   head_mean=networks.actor_head(cfg, gcttt.head(params), feats)[0], target=target,
                   loss=gcttt.bc_loss(gcttt.head(params), cfg, feats, target, ok),
                   adapted_loss=gcttt.bc_loss(first, cfg, feats, target, ok),
                   residual=residual_lib.deterministic(networks.actor_head(cfg, gcttt.head(params), feats)[0],
                                                            residual_lib.scale(cfg)),
                   adapted=residual_lib.deterministic(networks.actor_head(cfg, first, feats)[0],
                                                           residual_lib.scale(cfg)),
                   wave=gcttt.residual(cfg, params, heads, ctx._replace(
                       tokens=ctx.tokens[:1].repeat(2, 0), base_action=ctx.base_action[:1].repeat(2, 0),
                       instruction=ctx.instruction[:1].repeat(2, 0))))
        return out

    out = jax.tree.map(np.asarray, run(jax.random.key(0), d, tokens0, goals))
    assert set(out["heads"]) == set(networks.HEAD_LAYERS)  # nothing but the output head adapts
    assert not np.allclose(out["heads"]["mean"]["kernel"][0], out["heads"]["mean"]["kernel"][1])  # each env its own
    # the actor is its head after its features
    np.testing.assert_allclose(out["head_mean"], out["actor"], rtol=1e-5, atol=1e-7)
    # the behaviour-cloning loss on D_good falls, and the adapted residual moves towards the cloned ones
    assert out["adapted_loss"] < out["loss"] - 1.0
    err = lambda r: float(np.mean(np.square(r - out["target"])))
    assert err(out["adapted"]) < 0.8 * err(out["residual"])
    np.testing.assert_allclose(out["wave"][0], out["adapted"][0], rtol=1e-4, atol=1e-6)  # env 0 acts with its head
    assert not np.allclose(out["wave"][1], out["adapted"][0])


# ----------------------------------------------------------------------------------------------- end to end

@pytest.mark.slow  # four smoke trainings on the real suite, their exports and one evaluation (~6 min on 2 cores)
def test_the_baselines_train_export_and_evaluate_end_to_end(tmp_path):
    """train -> export -> evaluation for ResAct (App. B.4's inputs), R2A and GC-TTT on the real MJX suite: the same
    env steps and gradient steps as EFN's run at the same total_steps, GC-TTT's export holding its replay D (the
    offline bank and rollouts of its pre-trained policy), and every row of the table filled."""
    import functools
    import json

    import envs
    from efn_jax.evaluation import pipeline
    from efn_jax.running import experiment, runs
    from efn_jax.running.checkpoint import load_policy

    spec = envs.spec("spatial", horizon=25)
    cfg = config_lib.smoke().replace(train=dict(eval_episodes=0))
    counts = {}
    for name in config_lib.LEARNER_SETTINGS:
        run_dir = tmp_path / f"{name}-spatial"
        result = experiment.train(config_lib.with_learner(cfg, name), spec, str(run_dir),
                                  bank_dir=str(tmp_path / "bank"), log=lambda msg: None)
        assert result.status == "done", result.message
        last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
        counts[name] = (last["env_steps"], last["grad_steps"])
    assert len(set(counts.values())) == 1 and counts["efn"][1] > 0, counts
    offline = load_policy(str(tmp_path / "efn-spatial" / "policy")).bank
    replay = load_policy(str(tmp_path / "gcttt-spatial" / "policy")).bank
    assert int(bank_lib.num_rollouts(replay)) > int(bank_lib.num_rollouts(offline))
    assert not np.array_equal(np.asarray(replay.executed), np.asarray(replay.actions))  # its own residuals
    plan = runs.plan_suites(str(tmp_path / "efn-{suite}"), ["spatial"], envs.list_suites(),
                            env_version=envs.ENV_VERSION)
    settings = pipeline.EvalSettings(vol=(2,), episodes_per_task=1, wave_envs=8, plots=False)
    results = pipeline.evaluate(functools.partial(envs.spec, horizon=25), plan, settings, str(tmp_path / "eval"),
                                  baseline_templates={n: str(tmp_path / f"{n}-{{suite}}") for n in pipeline.BASELINES},
                                  env_version=envs.ENV_VERSION)
    methods = results["suites"]["spatial"]["methods"]
    assert list(methods) == ["base", "knn_rag", "resact", "r2a", "gcttt", "efn_vol2"]
    assert all("summary" in m for m in methods.values()), methods


def _tables_script():
    from scripts import load_script

    return load_script("tables", "bench", "tables.py")


def test_the_paper_tables_render_from_the_parts_outputs(tmp_path, monkeypatch):
    """bench/tables.py: mean ± spread over the seeds that ran with the pooled Wilson interval, "not run" where a
    part left nothing, and the two EFN rows' order "not run" (never "held") when they are the same episodes."""
    import json

    tables = _tables_script()
    monkeypatch.setattr(tables, "SUITES", ("object",))
    empty = tables.tables_markdown(str(tmp_path / "none"))
    assert empty.count("not run") > 30 and "held" not in empty

    def write(part, sub, methods):
        path = tmp_path / part / sub / "results.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(dict(suites=dict(object=dict(methods=methods)))))

    entry = lambda rate, n=100, **kw: dict(summary=dict(success=rate, successes=int(rate * n / 100), episodes=n,
                                                        steps=20.0, ci_low=0, ci_high=100), **kw)
    flat = [dict(offered=3, admitted=3, stored_rollouts=10), dict(offered=2, admitted=2, stored_rollouts=13)]
    for seed, (base, efn) in enumerate([(60.0, 80.0), (70.0, 90.0)]):
        write(f"t1_object_s{seed}_eval", "eval", dict(base=entry(base), efn_vol300=entry(efn, curve=flat),
                                                      efn_vol1000=entry(efn, curve=flat, final_bank=dict(rollouts=13))))
        write(f"abl_object_no_sac_s{seed}", "eval", dict(efn_vol1000=entry(efn - 20)))
    write("growth_object_s0", "all_env", dict(efn_vol1000=entry(75.0, final_bank=dict(rollouts=40))))
    run = tmp_path / "t1_object_s0_r2a" / "t1-object-r2a-s0"
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text(json.dumps(dict(env_steps=614400, grad_steps=19200)) + "\n")
    text = tables.tables_markdown(str(tmp_path))
    lo, hi = (100 * x for x in tables_wilson(130, 200))
    assert f"| Base | 65.0 ± 7.1 [{lo:.1f}, {hi:.1f}] (2 of 3 seeds) | 20.0 | 65.0 |" in text
    assert "| +R2A | not run | not run | not run |" in text
    assert "+EFN (Vol=1000) at or above +EFN (Vol=300) on average: 85.0 vs 85.0, **not run: the two rows are the " \
           "same episodes in every seed**" in text
    assert "r2a: s0: 614,400 / 19,200; s1: not run" in text
    assert "| w/o SAC | 65.0 ± 7.1" in text and "| -20.0 |" in text
    assert "| all rollouts, env success flag | 75.0 [" in text and "(1 of 3 seeds) | 20.0 | 40 |" in text


def tables_wilson(k, n):
    from efn_jax.metrics import wilson_interval

    return wilson_interval(k, n)
