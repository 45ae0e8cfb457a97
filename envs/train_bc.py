"""Trains the BC base policy (`envs.bc_policy`) and writes the shipped weights with their manifest.

    python -m envs.train_bc                       # the shipped weights (2-core CPU: see the manifest's seconds)
    python -m envs.train_bc --demos_per_task 64 --steps 2000 --out /tmp/bc   # a smaller one elsewhere
    python -m envs.train_bc --demo_file /tmp/demos.npz     # keep the demonstrations: a rerun only trains

Collection and the manifest's evaluation run the suites side by side in ``--workers`` processes (default: one per
CPU core), the same episodes as one after the other.

Demonstrations: successful episodes of the scripted controller with its systematic perception errors and its
premature release switched off (``DEMO_CONTROLLER``), its per-episode grasp and placement noise and its
per-decision action noise kept. Why: a VLA is cloned from successful demonstrations, and its failures are its own
(too few demonstrations, states its demonstrations never visited, errors that compound over a long task); cloning
the base controller's planted offsets would make the BC policy fail for the scripted policy's reasons instead. The
noise keeps the demonstrations diverse, so a few cover a task's layouts. Only successful episodes are kept, and
every task of a suite gets that suite's ``demos_per_task`` of them: the network's level is set by how many there
are.

Training: mean squared error between the decoded chunk and the demonstrated control chunk (all four control steps,
move and grip channels), AdamW with a cosine schedule; then ``--eval_episodes`` per suite (on evaluation seeds >=
1000, never used for choosing anything) go into the manifest with everything needed to redo the run.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs
from envs import bc_policy, rollout, tasks
from envs.base_policy import ControllerConfig
from efn_jax.metrics import wilson_interval

DEMO_CONTROLLER = ControllerConfig(systematic_errors=0.0, premature_prob=0.0)


@dataclasses.dataclass(frozen=True)
class BCTrainConfig:
    demos_per_task: tuple[int, ...] = (32, 96, 32, 96)  # successful demonstrations per task, per suite (SUITES order)
    steps: int = 6000  # gradient steps
    batch_size: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    data_seed: int = 0
    init_seed: int = 0
    collect_envs: int = 512  # envs stepped in parallel while collecting
    network: bc_policy.BCConfig = bc_policy.BCConfig()


def _record(state, action):
    return dict(entities=bc_policy.observe(state.pipeline_state, state.info), task=state.info["task_id"],
                action=action)


def collect_demos(suite: str, demos_per_task: int, num_envs: int, seed: int, log=print) -> dict:
    """{"entities" [N, 10, F], "task" [N], "action" [N, T_a, ctrl], "demo" [N]}: the decisions of
    ``demos_per_task`` successful episodes per task of ``suite`` by ``DEMO_CONTROLLER`` ("demo": the episode's rank
    among its task's demonstrations), plus "episodes" and "successes" tried, in batches of ``num_envs`` episodes.
    (The batch size is part of the data: MJX rounds a batch of another size differently, and the episodes drift
    apart.)"""
    env = envs.make(suite, controller=DEMO_CONTROLLER)
    ids = list(env.task_ids)
    need = {int(t): demos_per_task for t in ids}
    runner = rollout.make_runner(env, 10, _record)  # one compile for every batch
    parts, tried, won, batch = [], 0, 0, 0
    while any(n > 0 for n in need.values()):
        out = rollout.base_outcomes(env, num_envs, num_envs, seed * 7919 + batch, record=_record, runner=runner)
        batch += 1
        frames, alive = out["frames"][0], out["alive"][0]
        tried += len(out["success"])
        won += int(np.sum(out["success"]))
        for e, (task, ok) in enumerate(zip(out["task"], out["success"])):
            if ok and need[task] > 0:
                need[task] -= 1
                keep = alive[:, e]
                part = {k: v[keep, e] for k, v in frames.items()}
                part["demo"] = np.full(int(keep.sum()), demos_per_task - need[task] - 1, np.int32)  # its rank
                parts.append(part)
        log(f"  {suite}: {tried} episodes, {won} successful, {sum(need.values())} demonstrations still needed")
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return dict(data, episodes=tried, successes=won)


def bc_loss(params, network, batch, instructions):
    pred = network.apply(params, batch["entities"], instructions[batch["task"]], method=_batched_act)
    return jnp.mean(jnp.square(pred - batch["action"]))


def _batched_act(module, entities, instruction):
    return jax.vmap(module.act)(entities, instruction)


def train(data: dict, cfg: BCTrainConfig, log=print) -> tuple[dict, list]:
    """Behaviour cloning on ``data`` -> (params, [(step, loss)])."""
    network = bc_policy.BCNetwork(cfg.network)
    params = bc_policy.init_params(cfg.network, cfg.init_seed)
    instructions = jnp.asarray(bc_policy.load_instructions()["embeddings"], jnp.float32)
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, cfg.warmup, cfg.steps)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=cfg.weight_decay))
    arrays = {k: jnp.asarray(data[k]) for k in ("entities", "task", "action")}
    n = arrays["task"].shape[0]
    chunk = 100

    @jax.jit
    def run(params, opt_state, key):
        def step(carry, k):
            params, opt_state = carry
            idx = jax.random.randint(k, (cfg.batch_size,), 0, n)
            batch = jax.tree.map(lambda x: x[idx], arrays)
            loss, grads = jax.value_and_grad(bc_loss)(params, network, batch, instructions)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), jax.random.split(key, chunk))
        return params, opt_state, jnp.mean(losses)

    opt_state = opt.init(params)
    key = jax.random.key(cfg.init_seed + 1)
    curve, t0 = [], time.time()
    for i in range(math.ceil(cfg.steps / chunk)):
        params, opt_state, loss = run(params, opt_state, jax.random.fold_in(key, i))
        curve.append(((i + 1) * chunk, float(loss)))
        if (i + 1) % 10 == 0 or i == 0:
            log(f"  step {(i + 1) * chunk}/{cfg.steps}: loss {float(loss):.4f} ({time.time() - t0:.0f}s)")
    return params, curve


def suite_success(params, network: bc_policy.BCConfig, suite: str, episodes: int, num_envs: int, seed: int) -> dict:
    """{"episodes", "successes", "success" %, "ci95" [%, %]} of the BC policy ``params`` alone on ``suite``."""
    res = rollout.base_outcomes(envs.make(suite, base=bc_policy.BCPolicy(params, network)), episodes, num_envs, seed)
    k, n = int(np.sum(res["success"])), len(res["success"])
    lo, hi = wilson_interval(k, n)
    return dict(episodes=n, successes=k, success=round(100 * k / n, 2), ci95=[round(100 * lo, 2), round(100 * hi, 2)])


def success_per_suite(params, network: bc_policy.BCConfig, episodes: int, num_envs: int, seed: int,
                      suites=tasks.SUITES, workers: int = 1) -> dict:
    """{suite: ``suite_success``}, the suites in ``workers`` processes (the longest episodes first)."""
    host = jax.tree.map(np.asarray, params)
    order = sorted(suites, key=tasks.suite_horizon, reverse=True)
    got = dict(zip(order, rollout.in_processes(suite_success, [(host, network, s, episodes, num_envs, seed)
                                                               for s in order], workers)))
    return {s: got[s] for s in suites}


CHECK_SUITE, CHECK_EPISODES = "spatial", 8


def reproduction_check(policy, seed: int) -> dict:
    """The outcomes of a few episodes, for the test that the shipped weights still produce them."""
    res = rollout.base_outcomes(envs.make(CHECK_SUITE, base=policy), CHECK_EPISODES, CHECK_EPISODES, seed)
    return dict(suite=CHECK_SUITE, episodes=CHECK_EPISODES, seed=seed, success=res["success"], steps=res["steps"])


def collect_all(cfg: BCTrainConfig, log=print, workers: int = 1) -> tuple[dict, dict]:
    """(the demonstrations of every suite, {suite: episodes tried, successes, decisions kept, demos_per_task}); the
    suites in ``workers`` processes, the most decisions to collect first."""
    jobs = {suite: (suite, k, cfg.collect_envs, cfg.data_seed + tasks.SUITES.index(suite), log)
            for suite, k in zip(tasks.SUITES, cfg.demos_per_task)}
    order = sorted(jobs, key=lambda s: jobs[s][1] * tasks.suite_horizon(s), reverse=True)
    got = dict(zip(order, rollout.in_processes(collect_demos, [jobs[s] for s in order], workers)))
    parts, stats = [], {}
    for suite, k in zip(tasks.SUITES, cfg.demos_per_task):
        d = got[suite]
        stats[suite] = dict(episodes=d.pop("episodes"), successes=d.pop("successes"), decisions=int(d["task"].shape[0]),
                            demos_per_task=k)
        parts.append(d)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, stats


def _collection_key(cfg: BCTrainConfig) -> dict:
    """What decides which episodes a collection holds (beside the counts): the same key, the same demonstrations."""
    return dict(env_version=envs.ENV_VERSION, controller=dataclasses.asdict(DEMO_CONTROLLER),
                collect_envs=cfg.collect_envs, data_seed=cfg.data_seed)


def demonstrations(cfg: BCTrainConfig, path: str | None, log=print, workers: int = 1) -> tuple[dict, dict, float]:
    """(data, stats, collection seconds) for ``cfg``: from ``path`` (an .npz ``collect_all`` wrote, with the same
    collection key and at least ``cfg``'s demonstrations per task: its first ones, the very episodes collecting them
    would give) or collected (and then written to ``path`` when given)."""
    meta_path = None if path is None else path + ".json"
    if path and os.path.exists(path):
        with open(meta_path) as f:
            meta = json.load(f)
        if meta["key"] != _collection_key(cfg):
            raise ValueError(f"{path} was collected with {meta['key']}, not {_collection_key(cfg)}")
        short = [s for s, k in zip(tasks.SUITES, cfg.demos_per_task) if meta["stats"][s]["demos_per_task"] < k]
        if short:
            raise ValueError(f"{path} holds fewer demonstrations per task than asked on {', '.join(short)}")
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        suite_of = np.asarray([tasks.SUITES.index(t.suite) for t in tasks.TASKS])[data["task"]]
        keep = data["demo"] < np.asarray(cfg.demos_per_task)[suite_of]
        log(f"demonstrations: the first of {path} ({int(keep.sum())} of {keep.size} decisions)")
        return {k: v[keep] for k, v in data.items()}, dict(meta["stats"], file=os.path.basename(path)), meta["seconds"]
    t0 = time.time()
    data, stats = collect_all(cfg, log, workers)
    seconds = round(time.time() - t0, 1)
    if path:
        np.savez(path, **data)
        with open(meta_path, "w") as f:
            json.dump(dict(key=_collection_key(cfg), stats=stats, seconds=seconds), f, indent=1)
    return data, stats, seconds


def run(cfg: BCTrainConfig, eval_episodes: int, eval_seed: int, out_dir: str | None, log=print,
        demo_file: str | None = None, workers: int = 1) -> dict:
    """Collects (or reads from ``demo_file``, `demonstrations`), trains, evaluates and (with ``out_dir``) writes
    ``bc_policy.msgpack`` and ``bc_policy.json``; collection and evaluation run the suites in ``workers``
    processes."""
    data, demo_stats, t_collect = demonstrations(cfg, demo_file, log, workers)
    log(f"demonstrations: {data['task'].shape[0]} decisions (collected in {t_collect:.0f}s)")
    t0 = time.time()
    params, curve = train(data, cfg, log)
    t_train = time.time() - t0
    policy = bc_policy.BCPolicy(params, cfg.network)
    success = (success_per_suite(params, cfg.network, eval_episodes, min(eval_episodes, 256), eval_seed,
                                 workers=workers) if eval_episodes else {})
    check = reproduction_check(policy, eval_seed)
    manifest = dict(
        format="efn_jax.bc_policy", env_version=envs.ENV_VERSION, network=dataclasses.asdict(cfg.network),
        parameters=int(sum(x.size for x in jax.tree.leaves(params))),
        training={k: v for k, v in dataclasses.asdict(cfg).items() if k != "network"},
        demonstrations=dict(controller=dataclasses.asdict(DEMO_CONTROLLER), per_suite=demo_stats,
                            decisions=int(data["task"].shape[0])),
        check=check, final_loss=curve[-1][1], loss_curve=curve[:: max(len(curve) // 20, 1)],
        success=dict(seed=eval_seed, episodes_per_suite=eval_episodes, per_suite=success),
        seconds=dict(collect=t_collect, train=round(t_train, 1), evaluate=round(time.time() - t0 - t_train, 1)),
        workers=workers, device=jax.devices()[0].device_kind, jax=jax.__version__,
        command="python -m envs.train_bc " + " ".join(sys.argv[1:]))
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        bc_policy.save(params, manifest, os.path.join(out_dir, os.path.basename(bc_policy.WEIGHTS_FILE)),
                       os.path.join(out_dir, os.path.basename(bc_policy.MANIFEST_FILE)))
    return manifest


def main(argv=None) -> int:
    d = BCTrainConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--demos_per_task", default=",".join(map(str, d.demos_per_task)),
                   help=f"successful demonstrations per task: one count, or one per suite ({','.join(tasks.SUITES)})")
    p.add_argument("--demo_file", default=None, help="keep the demonstrations in this .npz: read when it exists (its "
                   "first ones), else collected and written there")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch_size", type=int, default=d.batch_size)
    p.add_argument("--learning_rate", type=float, default=d.learning_rate)
    p.add_argument("--data_seed", type=int, default=d.data_seed)
    p.add_argument("--init_seed", type=int, default=d.init_seed)
    p.add_argument("--layers", type=int, default=d.network.layers)
    p.add_argument("--eval_episodes", type=int, default=128, help="episodes per suite for the manifest (0: none)")
    p.add_argument("--eval_seed", type=int, default=2000, help="evaluation seed (>= 1000: reported, never tuned on)")
    p.add_argument("--out", default=scene_dir(), help="where bc_policy.msgpack and bc_policy.json go")
    p.add_argument("--workers", type=int, default=0, help="processes that collect and evaluate suites side by side "
                   "(0: one per CPU core, up to one per suite; 1 on an accelerator)")
    a = p.parse_args(argv)
    try:
        demos = tuple(int(x) for x in a.demos_per_task.split(","))
    except ValueError:
        demos = ()
    if len(demos) == 1:
        demos = demos * len(tasks.SUITES)
    if len(demos) != len(tasks.SUITES) or min(demos) <= 0:
        p.error(f"--demos_per_task must be one positive count or {len(tasks.SUITES)}, got {a.demos_per_task!r}")
    for name in ("steps", "batch_size"):
        if getattr(a, name) <= 0:
            p.error(f"--{name} must be positive, got {getattr(a, name)}")
    if a.steps <= d.warmup:
        p.error(f"--steps must exceed the learning-rate warm-up's {d.warmup} steps, got {a.steps}")
    if a.workers < 0:
        p.error(f"--workers must be 0 (one per core) or a positive count, got {a.workers}")
    cfg = BCTrainConfig(demos_per_task=demos, steps=a.steps, batch_size=a.batch_size,
                        learning_rate=a.learning_rate, data_seed=a.data_seed, init_seed=a.init_seed,
                        network=dataclasses.replace(d.network, layers=a.layers))
    try:
        manifest = run(cfg, a.eval_episodes, a.eval_seed, a.out, log=functools.partial(print, flush=True),
                       demo_file=a.demo_file, workers=a.workers or rollout.default_workers(len(tasks.SUITES)))
    except ValueError as e:
        p.exit(2, f"train_bc: error: {e}\n")
    print(json.dumps(manifest["success"], indent=1))
    print(f"wrote {a.out}/bc_policy.msgpack and bc_policy.json ({manifest['seconds']})")
    return 0


def scene_dir() -> str:
    return os.path.dirname(bc_policy.WEIGHTS_FILE)


if __name__ == "__main__":
    sys.exit(main())
