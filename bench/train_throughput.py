"""Training throughput: EFN's residual-SAC training SPS next to raw env stepping with the base policy and next to
brax's own SAC on the same env, in ONE run, per num_envs.

    python bench/train_throughput.py --out bench/results/train_throughput.json --md bench/results/train_throughput.md
    python bench/train_throughput.py --quick --out /tmp/tt.json     # CPU check of the script (8 envs, smoke preset)
    # a sweep split over several commands on the same card: later calls add their rows to the same --out
    python bench/train_throughput.py --num_envs 256,1024 --out R.json
    python bench/train_throughput.py --num_envs 4096 --append --out R.json --md R.md

One env step is one DECISION (a chunk of T_a control steps x `substeps` physics steps; 4 x 4 = 16 physics
steps with the shipped suites). All SPS figures count env decision steps summed over envs, per second.

1. raw: ``envs.spec(suite).make_env(n)`` (fresh-key auto-reset) with the frozen base policy in the loop: a jitted
   ``lax.scan`` of decisions, each ``vmap(policy.latent_action)`` -> ``vmap(policy.decode)`` -> ``env.step``.
   Reports decision steps/s and physics steps/s (x T_a x substeps).
2. efn: the real training loop with the ``default`` preset (``cfg.replace(train=dict(num_envs=n))``; batch 256, 8
   gradient steps per actor step) on the offline bank of ``efn_jax.running.experiment.offline_bank`` (the frozen base
   policy on every task of the suite), the trainer of ``experiment.make_trainer`` and its ``experiment.jit_epoch``
   (the bank an argument, the carry donated), compiled ahead of time (compile time reported separately). One
   untimed warm-up epoch runs (the replay then holds >= one batch, so every timed actor step runs its gradient
   steps), then whole epochs are timed (each followed by the host read of its metrics, as ``experiment.train``
   does). SPS = n * actor steps / wall time.
   Time split of one actor step (``--skip_split`` skips it): the pieces of ``Trainer._actor_step`` and
   ``Trainer._updates`` jitted SEPARATELY on the live training state and timed per call (median, each call
   synchronised; per-call dispatch overhead is reported as ``noop``), as fractions of the measured actor step.
   The three similarities are ``efn_jax.learning.reward.step_similarities``; the replay insert inserts a transition built
   as ``Trainer._actor_step`` builds it. Inside the fused epoch the pieces can overlap or fuse, so the parts need
   not add up exactly.
3. brax: ``brax.training.agents.sac.train`` on the SAME env (``envs.make(suite)`` under the same
   ``VmapWrapper`` + ``FreshAutoResetWrapper`` stack as ``make_batched``), with a small adapter that flattens the
   token observation [L, C] -> [L*C] and reshapes brax's flat action [T_a*ctrl_dim] to the env's control chunk.
   brax SAC acts directly in CONTROL space without the base policy, retrieval or shaped reward: it is a
   throughput peer, not a method. Same batch size, ``grad_updates_per_step`` = EFN's updates per actor step,
   num_envs = n, (256, 256) MLPs, lr 3e-4, gamma 0.98, tau 0.005, replay capacity = EFN's, updates from the
   first actor step on (like EFN, whose updates start once a batch is stored). It runs ``--brax_epochs`` training
   epochs; brax's own ``training/sps`` of the first epoch includes its compile, so the SPS reported is that of the
   later epochs (compile ~= first epoch time - later epoch time). brax's evaluator (outside ``training/sps``) runs
   on a physics-free null env to spare an MJX compile.
   brax 0.14.2 needs ``bench/brax_compat.py`` on jax >= 0.10 (``jax.device_put_replicated`` was removed).

The table prints the card (``jax.devices()[0].device_kind``); ``--out`` writes every number as JSON, rewritten
after each measurement so that a run cut short keeps what it measured. A measurement that fails ends the script
with its traceback and a non-zero exit status (what was measured before it stays in ``--out``). Compiles go
through the persistent compilation cache in ``--cache_dir`` (default ``.jax_cache``; '' disables): on a rerun
compile times are cache hits.
"""
from __future__ import annotations

import argparse
import functools
import gc
import json
import math
import os
import statistics
import sys
import time

# bench/, for _util and brax_compat: on sys.path already when run as a script, not when imported by file path
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

GOAL_RATIO = 1 / 1.5  # the throughput goal: EFN's training SPS within 1.5x of brax SAC's


def parse_args(argv=None):
    from _util import CACHE_DIR

    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n")[:2]),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--num_envs", default=None, help="comma-separated env counts (default 256,1024,4096; quick: 8)")
    p.add_argument("--suite", default="spatial", help="spatial | object | goal | long")
    p.add_argument("--seconds", type=float, default=None, help="timing budget per measurement (default 10; quick 2)")
    p.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU check of the script")
    p.add_argument("--preset", default=None, help="EFN preset (default: default; quick: smoke)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override an EFN config field, as train.py --set (repeatable)")
    p.add_argument("--steps_per_epoch", type=int, default=None, help="EFN actor steps per jitted epoch "
                   "(default: the preset's; quick: 5)")
    p.add_argument("--replay_capacity", type=int, default=None, help="override the replay capacity (EFN and brax)")
    p.add_argument("--raw_decisions", type=int, default=None,
                   help="decisions per jitted raw call (default 50; quick 5)")
    p.add_argument("--bank_dir", default=None, help="offline bank dir (default: experiment.offline_bank's "
                   "runs/banks/<suite>-<hash>, built if missing; quick: a temporary dir)")
    p.add_argument("--rollouts_per_task", type=int, default=None, help="offline bank rollouts per task "
                   "(default: the preset's; quick: 1)")
    p.add_argument("--brax_epochs", type=int, default=2, help="brax SAC training epochs (the first includes compile)")
    p.add_argument("--skip_raw", action="store_true")
    p.add_argument("--skip_efn", action="store_true")
    p.add_argument("--skip_brax", action="store_true")
    p.add_argument("--skip_split", action="store_true", help="skip the EFN actor-step time split")
    p.add_argument("--cache_dir", default=CACHE_DIR, help="persistent compilation cache ('' to disable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--physics", choices=("jax", "warp"), default="jax",
                   help="MJX backend of the raw and EFN rows' env step (brax SAC's row always runs on jax)")
    p.add_argument("--out", default=None, help="JSON results path")
    p.add_argument("--md", default=None, help="also write the Markdown tables here")
    p.add_argument("--append", action="store_true", help="keep the rows already in --out (same card only) for "
                   "env counts not measured now, so a long sweep can be split over several commands")
    args = p.parse_args(argv)
    q = args.quick
    args.num_envs = [int(x) for x in (args.num_envs or ("8" if q else "256,1024,4096")).split(",") if x.strip()]
    args.seconds = args.seconds if args.seconds is not None else (2.0 if q else 10.0)
    args.preset = args.preset or ("smoke" if q else "default")
    args.raw_decisions = args.raw_decisions or (5 if q else 50)
    if q and args.steps_per_epoch is None:
        args.steps_per_epoch = 5
    if q and args.rollouts_per_task is None:
        args.rollouts_per_task = 1
    if any(n <= 0 for n in args.num_envs) or args.seconds <= 0 or args.brax_epochs < 2:
        p.error("--num_envs must be positive, --seconds > 0, --brax_epochs >= 2")
    return args


# ----------------------------------------------------------------------------------------------- helpers
def _block(x):
    import jax
    return jax.block_until_ready(x)


def efn_config(args, n: int):
    from efn_jax import config as config_lib

    cfg = config_lib.get_preset(args.preset)
    train = dict(num_envs=n, seed=args.seed)
    if args.steps_per_epoch:
        train["steps_per_epoch"] = args.steps_per_epoch
    sac = dict(replay_capacity=args.replay_capacity) if args.replay_capacity else {}
    bank = dict(rollouts_per_task=args.rollouts_per_task) if args.rollouts_per_task else {}
    return config_lib.override(cfg.replace(train=train, sac=sac, bank=bank), args.set)


@functools.lru_cache(maxsize=None)
def env_spec(suite: str, physics: str):
    import envs

    return envs.spec(suite, physics=physics)


# ----------------------------------------------------------------------------------------------- 1. raw
def measure_raw(args, n: int) -> dict:
    import jax

    from _util import aot, timed_calls

    spec = env_spec(args.suite, args.physics)
    env, policy = spec.make_env(n), spec.policy
    inner = env.unwrapped
    physics_per_decision = inner.action_tokens * inner.substeps
    t_len = args.raw_decisions

    def rollout(state, rng):
        def body(s, k):
            latent = jax.vmap(policy.latent_action)(s, jax.random.split(k, n))
            return env.step(s, jax.vmap(policy.decode)(latent)), None

        return jax.lax.scan(body, state, jax.random.split(rng, t_len))[0]

    state = jax.jit(env.reset)(jax.random.key(args.seed))
    rng = jax.random.key(args.seed + 1)
    compiled, compile_s = aot(jax.jit(rollout, donate_argnums=0), state, rng)
    holder = {"s": compiled(state, rng), "i": 0}  # warm-up call
    _block(holder["s"])

    def call():
        holder["i"] += 1
        holder["s"] = compiled(holder["s"], jax.random.fold_in(rng, holder["i"]))
        _block(holder["s"].done)

    times = timed_calls(call, args.seconds)
    per_call = statistics.median(times)
    dsps = n * t_len / per_call
    return dict(decision_sps=dsps, physics_sps=dsps * physics_per_decision, physics_per_decision=physics_per_decision,
                decisions_per_call=t_len, calls=len(times), median_call_s=per_call, compile_s=compile_s)


# ----------------------------------------------------------------------------------------------- bank
_BANK: dict = {}


def get_bank(args):
    """The offline bank of ``experiment.offline_bank`` (built once per run, reused for every num_envs)."""
    if "bank" in _BANK:
        return _BANK["bank"], _BANK["info"]
    import jax

    from _util import scratch_dir
    from efn_jax.memory import bank as bank_lib
    from efn_jax.running import experiment

    cfg = efn_config(args, args.num_envs[0])
    bank_dir = args.bank_dir
    if bank_dir is None and args.quick:
        bank_dir = os.path.join(scratch_dir("efn-bench-bank-"), "bank")
    t0 = time.perf_counter()
    bank, used_dir = experiment.offline_bank(cfg, env_spec(args.suite, args.physics), bank_dir)
    jax.block_until_ready(bank.keys)
    info = dict(dir=used_dir, seconds=time.perf_counter() - t0, rows_capacity=int(bank.capacity),
                max_rollouts=int(bank.max_rollouts), rows_filled=int(bank_lib.num_rows(bank)),
                rollouts=int(bank_lib.num_rollouts(bank)), rollouts_per_task=cfg.bank.rollouts_per_task)
    _BANK.update(bank=bank, info=info)
    return bank, info


# ----------------------------------------------------------------------------------------------- 2. EFN
def measure_efn(args, n: int, split: bool, raw: dict | None = None) -> dict:
    import jax

    from _util import aot
    from efn_jax.running import experiment

    cfg = efn_config(args, n)
    bank, _ = get_bank(args)
    spec = env_spec(args.suite, args.physics)
    trainer, placed, _ = experiment.make_trainer(cfg, spec, bank)
    steps = cfg.train.steps_per_epoch
    t0 = time.perf_counter()
    carry = jax.jit(trainer.init)(trainer.replicate(jax.random.key(cfg.train.seed)), placed)
    _block(carry)
    init_s = time.perf_counter() - t0
    epoch, compile_s = aot(experiment.jit_epoch(trainer), carry, placed, steps)
    t0 = time.perf_counter()
    carry, metrics = epoch(carry, placed)
    _block(metrics)
    warm_s = time.perf_counter() - t0
    epochs = max(1, min(100, round(args.seconds / max(warm_s, 1e-6))))
    times, last = [], None
    for _ in range(epochs):
        t0 = time.perf_counter()
        carry, metrics = epoch(carry, placed)
        last = {k: float(v) for k, v in jax.device_get(metrics).items()}  # host sync, as experiment.train does
        times.append(time.perf_counter() - t0)
    total = sum(times)
    inner = trainer.trainer  # the one group's Trainer
    unwrapped = inner.env.unwrapped
    out = dict(sps=n * steps * epochs / total, sps_median_epoch=n * steps / statistics.median(times),
               steps_per_epoch=steps, timed_epochs=epochs, epoch_s=times, warmup_epoch_s=warm_s,
               compile_s=compile_s, init_s=init_s, actor_step_ms=1e3 * total / (epochs * steps),
               batch_size=cfg.sac.batch_size, updates_per_step=cfg.sac.updates_per_step,
               replay_capacity=cfg.sac.replay_capacity, replay_size_end=int(inner.replay_buffer.size(carry.replay)),
               updating_fraction=last["updating"], grad_steps=last["grad_steps"], env_steps=last["env_steps"],
               success_rate=last["success_rate"], retrieval_valid=last["retrieval_valid"],
               physics_per_decision=unwrapped.action_tokens * unwrapped.substeps)
    if split:
        out["split"] = measure_split(args, inner, placed, carry, out["actor_step_ms"], raw)
    return out


def measure_split(args, trainer, bank, carry, step_ms: float, raw: dict | None) -> dict:
    """Per-call times of the pieces of one actor step, jitted separately on the live training state. The env
    step is taken from the raw stepping run at the same n when there is one (its per-decision time minus the base
    policy's), which spares another compile of the MJX step."""
    import jax
    import jax.numpy as jnp

    from _util import median_ms, timed_calls
    from efn_jax.learning import sac
    from efn_jax.learning.act import context, row_tokens
    from efn_jax.memory.keys import mean_max_key
    from efn_jax.retrieval.retrieval import retrieve
    from efn_jax.learning.reward import step_similarities

    cfg, env, policy, n = trainer.config, trainer.env, trainer.policy, trainer.num_envs
    ts, ec, replay = carry.train, carry.env, carry.replay
    rng = jax.random.key(123)
    secs = max(0.3, min(2.0, args.seconds / 10))

    def base_fn(env_state, rng):
        base = jax.vmap(policy.latent_action)(env_state, jax.random.split(rng, n))
        return base, jax.vmap(policy.instruction)(env_state.info["task_id"])

    def retrieval_fn(bank, obs, instruction, rng):
        return retrieve(bank, mean_max_key(obs), instruction, rng, cfg.retrieval, deterministic=False)

    def actor_fn(actor_params, bank, ec, rng):
        ctx = context(cfg, bank, ec.env_state.obs, ec.base_action, ec.retrieved.row, ec.prev_tokens, ec.prev_action)
        residual, _ = sac.sample_action(cfg, actor_params, ctx, rng)
        return ctx.base_action + residual

    def env_fn(env_state, executed):
        return env.step(env_state, jax.vmap(policy.decode)(executed))

    def sims_fn(bank, obs, next_obs, retrieved):
        return step_similarities(obs, next_obs, row_tokens(bank, retrieved.row), row_tokens(bank, retrieved.successor))

    buffer = trainer.replay_buffer
    jit_base, jit_actor, jit_env = jax.jit(base_fn), jax.jit(actor_fn), jax.jit(env_fn)
    _, instruction = jit_base(ec.env_state, rng)
    parts = {
        "noop": median_ms(jax.jit(lambda x: x + 1), jnp.zeros(()), seconds=secs),
        "base_policy": median_ms(jit_base, ec.env_state, rng, seconds=secs),
        "actor": median_ms(jit_actor, ts.actor_params, bank, ec, rng, seconds=secs),
    }
    # retrieval and Sinkhorn costs do not depend on the values (full key scan, fixed iterations): the current frame
    # stands in for the next one and the previous frame for the current one, so no extra MJX compile is needed
    obs, other = ec.env_state.obs, ec.prev_tokens
    if raw and "decision_sps" in raw:
        raw_ms = 1e3 * n / raw["decision_sps"]  # base policy + decode + env step, fused in the raw scan
        parts["env_step"] = max(raw_ms - parts["base_policy"], 0.0)
        parts["env_step_source"] = "raw stepping per-decision time minus base_policy"
    else:
        executed = jit_actor(ts.actor_params, bank, ec, rng)
        parts["env_step"] = median_ms(jit_env, ec.env_state, executed, seconds=secs)
        parts["env_step_source"] = "jitted env.step(decode(.)) alone"
    parts["retrieval"] = median_ms(jax.jit(retrieval_fn), bank, obs, instruction, rng, seconds=secs)
    parts["similarities"] = median_ms(jax.jit(sims_fn), bank, other, obs, ec.retrieved, seconds=secs)
    # the replay state is not returned (no copy of the whole buffer); the epoch carries it in place
    parts["grad_steps"] = median_ms(jax.jit(lambda bank, ts, rb: trainer._updates(bank, ts, rb)[0::2]), bank, ts,
                                    replay, seconds=secs)
    # replay insert: donated and chained, so it updates the buffer in place as inside the epoch (last: it consumes
    # the carry's replay state). The values do not matter, only the shapes, which are Trainer._actor_step's.
    shapes = cfg.shapes
    zeros = lambda *shape: jnp.zeros((n,) + shape, jnp.float32)
    tok, act = shapes.token_shape, shapes.action_shape
    transition = sac.Transition(tokens=zeros(*tok), next_tokens=zeros(*tok), base_action=zeros(*act),
                                next_base_action=zeros(*act), residual=zeros(*act),
                                prev_tokens=trainer._replay_prev_tokens(zeros(*tok)), prev_action=zeros(*act),
                                row=zeros(), next_row=zeros(), reward=zeros(), discount=zeros(), mask=zeros(),
                                success=zeros(), task_id=zeros())
    insert = jax.jit(buffer.insert, donate_argnums=0)
    holder = {"rb": insert(replay, transition)}
    _block(holder["rb"])

    def one_insert():
        holder["rb"] = insert(holder["rb"], transition)
        _block(holder["rb"].insert_position)

    parts["replay_insert"] = 1e3 * statistics.median(timed_calls(one_insert, secs, min_calls=5, max_calls=200))
    parts["measured_step"] = step_ms
    pieces = ("base_policy", "actor", "env_step", "retrieval", "similarities", "replay_insert", "grad_steps")
    parts["sum_of_pieces"] = sum(parts[k] for k in pieces)
    parts["retrieval_plus_sims_frac"] = (parts["retrieval"] + parts["similarities"]) / step_ms
    for k in pieces:
        parts[f"{k}_frac"] = parts[k] / step_ms
    return parts


# ----------------------------------------------------------------------------------------------- 3. brax SAC
def flat_token_env(batched_env, token_shape, action_shape):
    """brax ``Env`` adapter over a batched token env: flat obs [E, L*C], flat actions [E, T_a*ctrl_dim].

    The inner batched ``State`` rides in ``pipeline_state``, so brax's outer wrappers (EvalWrapper) keep their
    ``info`` keys apart from the env's. ``info['truncation']`` = an episode ended by its horizon, not by success;
    ``info['steps']`` = decisions of the current episode (of the finished one on its last step)."""
    import jax.numpy as jnp
    from brax.envs.base import Env, State

    obs_size = int(math.prod(token_shape))
    act_size = int(math.prod(action_shape))

    class FlatTokenEnv(Env):
        def __init__(self, env):
            self.env = env

        @property
        def observation_size(self) -> int:
            return obs_size

        @property
        def action_size(self) -> int:
            return act_size

        @property
        def backend(self) -> str:
            return "mjx"

        @property
        def unwrapped(self):
            return self.env.unwrapped

        def _outer(self, inner, info):
            i = inner.info
            ended = i["episode_done"].astype(bool)
            steps = jnp.where(ended, i["last_steps"], i["steps"]).astype(jnp.float32)
            trunc = (ended & ~i["last_success"].astype(bool)).astype(jnp.float32)
            info = dict(info, truncation=trunc, steps=steps)
            return State(pipeline_state=inner, obs=inner.obs.reshape(inner.obs.shape[:-2] + (obs_size,)),
                         reward=inner.reward, done=inner.done, metrics=dict(inner.metrics), info=info)

        def reset(self, rng):
            return self._outer(self.env.reset(rng), {})

        def step(self, state, action):
            chunk = action.reshape(action.shape[:-1] + tuple(action_shape))
            inner = self.env.step(state.pipeline_state, chunk)
            info = {k: v for k, v in state.info.items() if k not in ("truncation", "steps")}
            return self._outer(inner, info)

    return FlatTokenEnv(batched_env)


def null_eval_env(obs_size: int, act_size: int):
    """A physics-free brax ``Env`` for brax's evaluator (flat obs of the right size, episodes of one step).

    ``brax.training.agents.sac.train`` always builds and runs an ``Evaluator``; its time is outside brax's own
    ``training/sps``, but on the real env it costs one more MJX compile per num_envs. The benchmark gives it this
    env instead; no training step ever sees it."""
    import jax.numpy as jnp
    from brax.envs.base import Env, State

    class NullEvalEnv(Env):
        observation_size = obs_size
        action_size = act_size
        backend = "none"

        def reset(self, rng):
            batch = rng.shape[:-1] if rng.dtype == jnp.uint32 else rng.shape
            zeros = jnp.zeros(batch)
            return State(pipeline_state=None, obs=jnp.zeros(batch + (obs_size,)), reward=zeros, done=zeros,
                         metrics={}, info=dict(steps=zeros, truncation=zeros))

        def step(self, state, action):
            one = jnp.ones_like(state.reward)
            return state.replace(done=one, info=dict(steps=state.info["steps"] + 1, truncation=0 * one))

    return NullEvalEnv()


def measure_brax(args, n: int, est_sps: float) -> dict:
    import brax_compat

    shims = brax_compat.install()  # before importing brax's SAC
    import jax
    from brax.envs.wrappers.training import VmapWrapper
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    import envs
    from envs.wrappers import FreshAutoResetWrapper

    cfg = efn_config(args, n)
    env = envs.make(args.suite)  # one env: brax's SAC batches it under the wrappers below
    horizon = env_spec(args.suite, "jax").horizon
    token_shape, action_shape = env.observation_size, env.action_shape
    null = null_eval_env(int(math.prod(token_shape)), int(math.prod(action_shape)))
    wrap = lambda e, **_: e if e is null else flat_token_env(FreshAutoResetWrapper(VmapWrapper(e)), token_shape,
                                                             action_shape)
    batch, updates = cfg.sac.batch_size, cfg.sac.updates_per_step
    epochs = args.brax_epochs
    actor_steps = max(2, math.ceil(args.seconds * est_sps / n))  # per epoch, sized from the raw stepping rate
    # EFN starts its gradient steps once a batch is stored; brax inserts an actor step before it samples, so with
    # n >= batch no prefill is needed (and none is compiled)
    min_replay = 0 if n >= batch else batch
    prefill_env_steps = -(-min_replay // n) * n
    num_timesteps = prefill_env_steps + epochs * actor_steps * n
    log: list = []
    start = time.perf_counter()

    def progress(step, metrics):
        log.append(dict(step=int(step), t=time.perf_counter() - start,
                        sps=float(metrics["training/sps"]) if "training/sps" in metrics else None,
                        buffer=float(metrics.get("training/buffer_current_size", float("nan")))))

    network = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(256, 256))
    sac.train(environment=env, num_timesteps=num_timesteps, episode_length=horizon, eval_env=null,
              wrap_env_fn=wrap, num_envs=n, num_eval_envs=4, learning_rate=cfg.sac.actor_lr,
              discounting=cfg.sac.gamma, tau=cfg.sac.tau, seed=args.seed, batch_size=batch,
              grad_updates_per_step=updates, min_replay_size=min_replay,
              max_replay_size=cfg.sac.replay_capacity, num_evals=epochs + 1, max_devices_per_host=1,
              network_factory=network, progress_fn=progress)
    total_s = time.perf_counter() - start
    sps = [r["sps"] for r in log if r["sps"] is not None]
    if len(sps) < 2:
        raise RuntimeError(f"brax reported {len(sps)} training epochs; need >= 2 (progress log: {log})")
    epoch_steps = actor_steps * n
    later = sps[1:]
    first_s, later_s = epoch_steps / sps[0], statistics.median([epoch_steps / s for s in later])
    return dict(sps=statistics.median(later), sps_per_epoch=sps, env_steps_per_epoch=epoch_steps,
                actor_steps_per_epoch=actor_steps, compile_s_est=first_s - later_s, total_train_call_s=total_s,
                batch_size=batch, grad_updates_per_step=updates, replay_capacity=cfg.sac.replay_capacity,
                replay_size_end=log[-1]["buffer"], min_replay_size=min_replay, num_timesteps=num_timesteps,
                shims=shims, jax_version=jax.__version__, physics_per_decision=env.action_tokens * env.substeps)


# ----------------------------------------------------------------------------------------------- report
def _ok(r: dict, key: str):
    """The measurement ``key`` of row ``r`` (None when it was skipped, or failed in a file written before failures
    ended the script)."""
    v = r.get(key)
    return v if isinstance(v, dict) and "error" not in v else None


def tables(result: dict) -> str:
    from _util import fmt

    rows = result["rows"]
    lines = [f"**Training throughput** — {result['device']} (`{result['device_kind']}`), jax {result['jax']}, "
             f"brax {result['brax']}, suite `{result['suite']}`, EFN preset `{result['preset']}`"
             + (f", physics `{result['physics']}` for raw and EFN (brax SAC: `jax`)"
                if result.get("physics", "jax") != "jax" else ""),
             "",
             "| num_envs | raw decision steps/s | raw physics steps/s | EFN training SPS | brax SAC SPS | EFN/brax "
             "| EFN/raw | goal EFN ≥ brax/1.5 | EFN compile s | brax compile s (est.) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        raw, efn, brx = (_ok(r, k) for k in ("raw", "efn", "brax"))
        e_b = efn["sps"] / brx["sps"] if efn and brx else None
        e_r = efn["sps"] / raw["decision_sps"] if efn and raw else None
        goal = None if e_b is None else ("yes" if e_b >= GOAL_RATIO else "no")
        lines.append("| " + " | ".join([
            str(r["num_envs"]), fmt(raw and raw["decision_sps"]), fmt(raw and raw["physics_sps"]),
            fmt(efn and efn["sps"]), fmt(brx and brx["sps"]), fmt(e_b), fmt(e_r), fmt(goal),
            fmt(efn and efn["compile_s"]), fmt(brx and brx["compile_s_est"])]) + " |")
    splits = [(r["num_envs"], _ok(r, "efn")["split"]) for r in rows
              if _ok(r, "efn") and isinstance(_ok(r, "efn").get("split"), dict)
              and "error" not in _ok(r, "efn")["split"]]
    if splits:
        keys = ("env_step", "base_policy", "retrieval", "similarities", "actor", "replay_insert", "grad_steps")
        lines += ["", "**EFN: one actor step, pieces jitted separately** (ms per call, median; % of the measured "
                  "actor step = epoch time / actor steps; env_step: " + splits[0][1]["env_step_source"]
                  + "; grad_steps: all gradient steps of one actor step incl. replay sampling)", "",
                  "| num_envs | measured step | " + " | ".join(keys) + " | sum of pieces "
                  "| noop dispatch | retrieval + 3 sims |",
                  "|" + "---|" * (len(keys) + 5)]
        for n, s in splits:
            cells = [f"{fmt(s[k])} ({100 * s[k + '_frac']:.0f}%)" for k in keys]
            lines.append(f"| {n} | {fmt(s['measured_step'])} | " + " | ".join(cells)
                         + f" | {fmt(s['sum_of_pieces'])} | {fmt(s['noop'])} | "
                         f"{100 * s['retrieval_plus_sims_frac']:.1f}% |")
    b = result.get("bank") or {}
    notes = [
        "",
        "- SPS = env decision steps (summed over envs) per second; one decision = "
        f"{result.get('physics_per_decision', '?')} physics steps. Compile excluded from every SPS.",
        "- raw: `envs.spec(suite).make_env` (fresh-key auto-reset) + frozen base policy (`latent_action` -> "
        "`decode`), jitted `lax.scan` of decisions.",
        "- EFN: `efn_jax.running.experiment.jit_epoch` of `experiment.make_trainer`'s trainer (base policy, retrieval, "
        "residual actor, env step, 3 Sinkhorn similarities, shaped reward, replay insert, gradient steps), timed over "
        "whole epochs after a warm-up epoch.",
        "- brax SAC: `brax.training.agents.sac.train` on the same env and auto-reset wrapper through a flat "
        "obs/action adapter; it acts directly in control space WITHOUT the base policy, retrieval or shaped reward "
        "(a throughput peer, not a method); its own `training/sps` of the epochs after the first (which compiles).",
    ]
    first_efn = next((_ok(r, "efn") for r in rows if _ok(r, "efn")), None)
    if first_efn and "batch_size" in first_efn:
        e = first_efn
        notes.append(f"- Both learners: batch {e['batch_size']}, {e['updates_per_step']} gradient steps per actor "
                     f"step, replay capacity {e['replay_capacity']:,}"
                     + (" (reduced via --replay_capacity)" if result["args"].get("replay_capacity") else "") + ".")
    if b and "error" not in b:
        notes.append(f"- Offline bank: {b['rollouts']} base rollouts ({b['rollouts_per_task']} per task), "
                     f"{b['rows_filled']:,} of {b['rows_capacity']:,} rows filled (retrieval scores every row).")
    if result.get("shims"):
        notes.append(f"- brax shims (bench/brax_compat.py): {', '.join(result['shims'])}.")
    if result.get("cache_note"):
        notes.append(f"- {result['cache_note']}")
    return "\n".join(lines + notes)


def main(argv=None) -> int:
    args = parse_args(argv)
    import brax
    import jax

    from _util import device_kind, device_name, fmt, use_compilation_cache, write_json, write_text

    cache_note = use_compilation_cache(args.cache_dir)
    result = dict(device=device_name(), device_kind=device_kind(), jax=jax.__version__, brax=brax.__version__,
                  suite=args.suite, preset=args.preset, physics=args.physics, args=vars(args), rows=[], bank=None,
                  shims=[], cache_note=cache_note)
    bank_prev = None
    if args.append and args.out and os.path.exists(args.out):
        with open(args.out) as f:
            prev = json.load(f)
        same = ("device_kind", "jax", "suite", "preset", "physics")
        if tuple(prev.get(k, "jax" if k == "physics" else None) for k in same) != tuple(result[k] for k in same):
            print(f"train_throughput.py: error: --append: {args.out} was measured on {prev.get('device_kind')} "
                  f"(jax {prev.get('jax')}, suite {prev.get('suite')}, preset {prev.get('preset')}, physics "
                  f"{prev.get('physics', 'jax')}); not mixing", file=sys.stderr)
            return 2
        result["rows"] = [r for r in prev.get("rows", []) if r["num_envs"] not in args.num_envs]
        for key in ("bank", "shims", "physics_per_decision"):
            if prev.get(key):
                result[key] = prev[key]
        result["appended_from_previous_run"] = [r["num_envs"] for r in result["rows"]]
        bank_prev = result["bank"]
        result["bank"] = None  # re-built (or reused from disk) if EFN runs now
    print(f"device: {result['device']}, brax {brax.__version__}; num_envs {args.num_envs}; "
          f"{args.seconds:g} s per measurement", flush=True)

    def save():
        for r in result["rows"]:
            raw, efn, brx = (_ok(r, k) for k in ("raw", "efn", "brax"))
            r["efn_over_brax"] = efn["sps"] / brx["sps"] if efn and brx else None
            r["efn_over_raw"] = efn["sps"] / raw["decision_sps"] if efn and raw else None
            r["goal_met"] = None if r["efn_over_brax"] is None else bool(r["efn_over_brax"] >= GOAL_RATIO)
        write_json(args.out, result)
        write_text(args.md, tables(result))

    def timed(name, fn):
        """``fn()`` with its wall time; an exception ends the script (what was saved before it stays)."""
        t0 = time.perf_counter()
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
        out = fn()
        out["wall_s"] = time.perf_counter() - t0
        brief = {k: v for k, v in out.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)}
        print(f"    {name}: " + ", ".join(f"{k}={fmt(v)}" for k, v in list(brief.items())[:10]), flush=True)
        gc.collect()
        return out

    for n in args.num_envs:
        row = dict(num_envs=n)
        result["rows"].append(row)
        result["rows"].sort(key=lambda r: r["num_envs"])
        if not args.skip_raw:
            row["raw"] = timed(f"raw stepping n={n}", lambda: measure_raw(args, n))
            result["physics_per_decision"] = row["raw"]["physics_per_decision"]
            save()
        if not args.skip_efn:
            if result["bank"] is None:
                result["bank"] = get_bank(args)[1]
                print(f"    bank: {result['bank']}", flush=True)
            row["efn"] = timed(f"EFN training n={n}", lambda: measure_efn(args, n, not args.skip_split, row.get("raw")))
            result.setdefault("physics_per_decision", row["efn"]["physics_per_decision"])
            if "split" in row["efn"]:
                s = row["efn"]["split"]
                print("    split (ms): " + ", ".join(f"{k}={fmt(v)}" for k, v in s.items()
                                                    if not k.endswith("_frac")), flush=True)
            save()
        if not args.skip_brax:
            raw = row.get("raw") or {}
            est = 0.5 * raw["decision_sps"] if "decision_sps" in raw else 20.0 * n
            row["brax"] = timed(f"brax SAC n={n}", lambda: measure_brax(args, n, est))
            result["shims"] = row["brax"]["shims"]
            result.setdefault("physics_per_decision", row["brax"]["physics_per_decision"])
            save()
    if result["bank"] is None and bank_prev:
        result["bank"] = bank_prev
    save()
    print()
    print(tables(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
