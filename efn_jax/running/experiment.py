"""The training pipeline a user calls from Python: the offline bank, residual SAC training, the final evaluation,
and the run directory they write (``train.py`` is a thin command line over it).

    import envs
    from efn_jax import config
    from efn_jax.running import experiment

    spec = envs.spec("spatial")                              # or an EnvSpec for your own env and base policy
    result = experiment.train(config.get_preset("default"), spec, "runs/spatial")
    result.eval["efn"]["success"], result.policy_dir          # the exported policy eval.py / load_policy read

An ``EnvSpec`` is everything the pipeline needs from an env family: a factory of batched auto-resetting envs
(brax-style, ``reset`` takes one key, ``obs`` are the frozen tokens, ``info`` holds ``task_id``,
``last_success``, ``last_steps``), the frozen base policy (``efn_jax.interface.BasePolicy``), the horizon and the
task ids. The library never imports ``envs``; the MJX suites build their spec with ``envs.spec``.

``train`` is a pipeline of the pieces named for what they do: every check first, before anything is written (the
run directory, ``efn_jax.running.rundir``; the bank, ``efn_jax.running.offline``; the memory, ``efn_jax.running.footprint``), then the
offline bank, the trainer, the epochs (``efn_jax.running.train_loop``, in chunks: ``efn_jax.running.chunks``; Ctrl-C:
``efn_jax.running.interrupts``), the final evaluation and the export.

A run directory holds config.json (the config and the spec's identity, written first), bank/ (the offline bank,
unless ``bank_dir`` puts it elsewhere), metrics.jsonl, tb/ (TensorBoard), checkpoints/ (orbax, the whole training
state for an exact resume), eval.json (EFN against the frozen base policy) and policy/ (the exported policy,
``efn_jax.running.checkpoint.load_policy``). Every learner of ``config.method.learner`` goes through the same pipeline;
GC-TTT's exported bank is its replay D (the offline bank and rollouts of the pre-trained policy,
``learners.gcttt.replay_bank``).
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax import config as config_lib
from efn_jax import learners
from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.interface import EnvSpec
from efn_jax.learning import controllers
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.controllers import Branch
from efn_jax.learning.sharding import choose_bank_placement, device_name, make_mesh, tree_nbytes
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.collect import run_episodes
from efn_jax.metrics import gap_outside_intervals, summarize
from efn_jax.retrieval.retrieval import distance_percentile
from efn_jax.running import checkpoint, chunks, footprint, offline, rundir, train_loop
from efn_jax.running.atomic import write_json
from efn_jax.running.interrupts import Interrupts
from efn_jax.running.offline import offline_bank
from efn_jax.running.parallel import ParallelTrainer
from efn_jax.running.trainer import teacher_for

EVAL_STREAM = 20_000  # seed offset of the final evaluation's keys


@dataclasses.dataclass
class TrainResult:
    status: str  # "done", "interrupted" or "nonfinite" (a loss became NaN/inf; the last state is checkpointed)
    epoch: int
    env_steps: int
    eval: dict | None = None  # the final evaluation (process 0 of a finished run)
    policy_dir: str | None = None
    message: str = ""


# ----------------------------------------------------------------------------------------------- evaluation
def final_evaluation(config: EFNConfig, spec: EnvSpec, bank, params, episodes: int, seed: int) -> dict:
    """The trained policy (frozen, deterministic: its learner's frozen controller) and the frozen base policy on the
    same reset keys, one episode per env; one compiled rollout serves both. The trained policy's row is
    ``learners.TRAINED`` whichever learner trained it."""
    env = spec.make_env(episodes)
    learner = learners.of(config)

    def rollout(params, bank, rng, index):
        branches = [Branch(controllers.base()), learner.frozen_branch(spec.policy, config, params, bank, episodes)]
        control, _, memory = controllers.switch_branches(branches, index)
        return run_episodes(env, spec.policy, control, memory, episodes, spec.horizon, rng, record=False)

    run = jax.jit(rollout)
    rng = jax.random.key(seed + EVAL_STREAM)
    results = {}
    for name, index in ((learners.TRAINED, 1), ("base", 0)):
        eps = run(params, bank, rng, jnp.int32(index))
        results[name] = summarize(eps.success, eps.steps, eps.finished)
    results["efn_beats_base"] = gap_outside_intervals(results[learners.TRAINED], results["base"])
    return results


def derive_residual(config: EFNConfig, spec: EnvSpec, bank, log: Callable = print) -> EFNConfig:
    """``config`` with its latent residual scale derived from ``network.residual_control`` and the base policy's
    decoder at the offline bank's base actions (``residual.derive_scale``; at most 1,024 of them), logged."""
    if config.network.residual_control is None:
        return config
    rows = np.flatnonzero(np.asarray(bank.valid))[:DERIVE_ROWS]
    if len(rows) == 0:
        raise UsageError("the offline bank holds no step to measure the decoder's gain at; set "
                         "network.residual_control=none and network.residual_scale")
    derived, gain = residual_lib.derive_scale(config, spec.policy.decode, np.asarray(bank.actions)[rows])
    log(f"residual: +-{config.network.residual_control:g} control units = +-{derived.network.residual_scale:.4g} "
        f"latent units (the decoder moves the control {gain:.4g} per latent unit at the base actions)")
    return derived


DERIVE_ROWS = 1024


def derive_copy_distance(config: EFNConfig, bank, log: Callable = print) -> EFNConfig:
    """``config`` with the copy path's d95 measured on the training bank (``retrieval.distance_percentile``), logged;
    unchanged without the copy path or where the run's config already holds it."""
    if not config.method.copy_path or config.method.copy_d95 is not None:
        return config
    d95 = distance_percentile(bank, seed=config.train.seed)
    if d95 is None:
        raise UsageError("method.copy_path needs a training bank with two rollouts of one task to measure its "
                         "retrieval distances; set method.copy_d95 or method.copy_path=false")
    log(f"copy path: d95 = {d95:.4g} (the bank's 95th-percentile distance to another rollout's nearest step)")
    return config.replace(method=dict(copy_d95=d95))


def inapplicable_settings(config: EFNConfig) -> list[str]:
    """The config's settings this run does not read, to report at start (a setting that cannot apply at all is
    refused by the config itself)."""
    notes = []
    if config.method.reward_source == "env":
        notes.append("reward.w_* and reward_norm (the critic learns from the env's success"
                     + (", less reward.lam_res ||Delta a / scale||^2)" if config.reward.lam_res else ")"))
    if config.sac.target_std is not None:
        notes.append(f"sac.entropy_kappa (sac.target_std {config.sac.target_std:g} sets the entropy target)")
    return notes


def check_groups(config: EFNConfig, spec: EnvSpec) -> None:
    """The data-parallel groups the spec and the config allow, and the shapes the spec's base policy gives."""
    t = config.train
    if not spec.splits_into_groups and t.groups > 1:
        raise UsageError(f"{spec.name!r} trains one group on one device; got {t.groups} groups")
    if config.bank.grow and t.groups > 1:
        raise UsageError(f"a bank that grows in training (bank.grow) needs one data-parallel group; got {t.groups}")
    spec.check_shapes(config, f"config {config.name!r}")


def make_trainer(config: EFNConfig, spec: EnvSpec, bank, num_devices: int = 1):
    """(ParallelTrainer over ``num_devices`` with ``config.train.groups`` groups, the bank placed for it)."""
    t = config.train
    check_groups(config, spec)
    mesh = make_mesh(num_devices)
    try:
        placement = choose_bank_placement(bank, mesh, t.bank_placement, t.bank_replicate_fraction)
        trainer = ParallelTrainer(config, spec.make_env(t.num_envs // t.groups), spec.policy, mesh,
                                  bank_sharded=placement == "sharded", horizon=spec.horizon,
                                  teacher=teacher_for(config, spec))
        trainer.trainer  # the per-group Trainer refuses what it cannot train (a teacher the spec lacks)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return trainer, trainer.place_bank(bank), placement


def jit_epoch(trainer):
    """The compiled training epoch: ``epoch_fn(carry, bank, num_steps)``. The carry is donated, so its replay
    buffer is updated in place; each static ``num_steps`` (a whole epoch, or a chunk of one) compiles once."""
    return jax.jit(trainer.epoch, static_argnums=2, donate_argnums=0)


# ----------------------------------------------------------------------------------------------- the pipeline
def check_arguments(config: EFNConfig, max_minutes: float | None, chunk_steps: int | None) -> None:
    if max_minutes is not None and not (isinstance(max_minutes, (int, float)) and 0 < max_minutes < math.inf):
        raise UsageError(f"max_minutes must be a positive finite number of minutes, got {max_minutes!r}")
    if chunk_steps is not None and not (isinstance(chunk_steps, int) and 1 <= chunk_steps):
        raise UsageError(f"chunk_steps must be a positive number of actor steps, got {chunk_steps!r}")


def chunk_length(config: EFNConfig, chunk_steps: int | None) -> int:
    """The actor steps of one compiled chunk: ``chunk_steps`` (at most an epoch), else ``chunks.auto_chunk_steps``
    for the first local device's platform."""
    t = config.train
    if chunk_steps is not None:
        return min(chunk_steps, t.steps_per_epoch)
    return chunks.auto_chunk_steps(t.steps_per_epoch, t.num_envs // t.groups, jax.local_devices()[0].platform)


def check_run(config: EFNConfig, spec: EnvSpec, run_dir: str, bank_dir: str, resume: bool,
              num_devices: int) -> tuple[rundir.Found, bool]:
    """Every check a run can fail before it writes anything: the run directory (what it holds against
    ``resume``), the resumed run's config and spec, the offline bank there (its origin; whether a collection
    fits), the training state's memory, and that the run directory can be written. Returns (what the run
    directory holds, whether the bank directory holds the bank to reuse)."""
    found = rundir.inspect(run_dir)
    rundir.check_start(found, resume)
    if resume:
        rundir.check_resumable(found.saved, config, spec.identity, run_dir)
        rundir.check_checkpoint(found)
    check_groups(config, spec)
    reuse = offline.check(config, spec, bank_dir)
    footprint.check_training_fits(config, spec, num_devices)
    rundir.check_writable(run_dir)
    return found, reuse


def train(config: EFNConfig, spec: EnvSpec, run_dir: str, *, bank_dir: str | None = None, resume: bool = False,
          max_minutes: float | None = None, num_devices: int = 1, command: str = "", chunk_steps: int | None = None,
          interrupts: Interrupts | None = None, log: Callable = print) -> TrainResult:
    """Trains EFN (or the ablation / baseline ``config.method`` names) on ``spec`` and writes the run directory.

    Every check runs before anything is written (``check_run``): a directory holding a finished or interrupted run
    is refused without ``resume``, and a bank or training state that cannot fit. The offline bank comes from
    ``bank_dir`` (default ``<run_dir>/bank``; collected there when missing); ``resume`` continues from the latest
    checkpoint in ``run_dir`` (same config and spec; only ``train.total_steps`` may grow), keeping metrics.jsonl's
    rows up to it; ``max_minutes`` stops training after that wall time (then checkpoints, evaluates and exports as
    usual). An epoch runs as compiled chunks of ``chunk_steps`` actor steps (default: ``chunk_length``). A signal
    (``interrupts``, entered here; default one that raises ``KeyboardInterrupt`` on a second signal) stops at the
    next chunk boundary, checkpoints and returns ``status="interrupted"``; a non-finite loss checkpoints and
    returns "nonfinite"."""
    check_arguments(config, max_minutes, chunk_steps)
    main = jax.process_index() == 0  # multi-host: process 0 writes logs, evaluates and exports
    bank_dir = bank_dir or offline.default_dir(run_dir)
    found, reuse = check_run(config, spec, run_dir, bank_dir, resume, num_devices)
    record = dict(command=command, device=_run_device(num_devices))
    log(f"run: {os.path.abspath(run_dir)}" + (f" (resuming from checkpoint {found.checkpoint})" if resume else ""))
    with interrupts or Interrupts() as stop:
        t_start = time.time()
        bank = None
        if reuse:  # read (and checked) before the run writes anything
            bank, bank_dir = offline_bank(config, spec, bank_dir, write=main, log=log, interrupts=stop)
        if not resume and main:  # first, where a bank is collected next: the directory says what it is meanwhile
            write_run_config(config, spec, run_dir, record)
        if bank is None:
            bank, bank_dir = offline_bank(config, spec, bank_dir, write=main, log=log, interrupts=stop)
        wall = dict(bank_s=round(time.time() - t_start, 1))
        config = derive_copy_distance(derive_residual(config, spec, bank, log), bank, log)
        for note in inapplicable_settings(config):
            log(f"not used by this run: {note}")
        loop = _make_loop(config, spec, bank, run_dir, resume, num_devices, chunk_steps, stop, max_minutes, main,
                          log)
        if main:  # the config as trained, with its derived residual scale (a resumed run's new length, command)
            write_run_config(config, spec, run_dir, record)
        started = time.time()
        try:
            status, message = train_loop.run(loop)
        finally:
            loop.writer.close()
        wall["train_s"] = round(time.time() - started, 1)  # every epoch of this process, compile included
        result = TrainResult(status, loop.epoch, int(loop.carry.train.env_steps),
                             message=message and f"{message} in {os.path.join(run_dir, 'checkpoints')}")
        if status == "done" and main:
            _finish(config, spec, loop, bank, bank_dir, run_dir, result, wall, record, t_start)
    return result


def _make_loop(config, spec, bank, run_dir, resume, num_devices, chunk_steps, stop, max_minutes, main, log):
    """The trainer, its initial (or restored) carry and bank, metrics.jsonl (truncated to the checkpoint a resumed
    run continues from), TensorBoard and the checkpoint writer, as a ``train_loop.Loop``."""
    from tensorboardX import SummaryWriter

    trainer, train_bank, placement = make_trainer(config, spec, bank, num_devices)
    t = config.train
    if t.groups > 1:
        log(f"data parallel: {t.groups} groups of {t.num_envs // t.groups} envs (batch "
            f"{config.sac.batch_size // t.groups} each) on {num_devices} device(s); bank "
            f"{tree_nbytes(bank) / 2**20:.0f} MiB {placement}")
    ckpt_dir = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    carry = jax.jit(trainer.init)(trainer.replicate(jax.random.key(t.seed)), train_bank)
    rows, partial = [], None
    if resume:
        carry, train_bank, rows, partial = _resume(config, run_dir, ckpt_dir, carry, train_bank, main, log)
    grow_fn = None
    if config.bank.grow:  # the policy's own successes join the bank between epochs; the bank is saved beside them
        first_own = int(bank.num_inserted)  # the offline bank's rollouts come first, the policy's own after
        grow_fn = jax.jit(lambda b, c: trainer.trainer.grow_bank(b, c, first_own), donate_argnums=(0, 1))

    def save(step, carry, train_bank):
        checkpoint.save_checkpoint(ckpt_dir, step, carry, replace=True)
        if grow_fn is not None and main:
            rundir.save_grown_bank(jax.device_get(train_bank), run_dir, step)

    epoch_steps = t.num_envs * t.steps_per_epoch
    chunk = chunk_length(config, chunk_steps)
    log(f"train: {math.ceil(t.total_steps / epoch_steps)} epochs of {t.steps_per_epoch} actor steps x "
        f"{t.num_envs} envs, each run in chunks of {chunk} steps (chunk_steps)")
    writer = (SummaryWriter(os.path.join(run_dir, "tb"), purge_step=int(carry.train.env_steps) + 1 if resume
                            else None) if main else train_loop.NullWriter())
    return train_loop.Loop(config, jit_epoch(trainer), carry, train_bank, math.ceil(t.total_steps / epoch_steps),
                           chunk, save, rundir.MetricsLog(os.path.join(run_dir, rundir.METRICS), rows, main),
                           writer, stop, grow_fn=grow_fn, partial=train_loop.part_of(partial),
                           max_minutes=max_minutes, main=main, log=log)


def _resume(config, run_dir, ckpt_dir, carry, train_bank, main, log):
    """(carry, training bank, metrics rows kept, the partial row of the epoch resumed in) from the latest checkpoint
    (for a growing bank, the checkpoint its saved bank belongs to); metrics.jsonl is rewritten to the rows kept."""
    step, grown = checkpoint.latest_step(ckpt_dir), None
    if config.bank.grow:
        step, grown = rundir.grown_bank(run_dir, step, checkpoint.all_steps(ckpt_dir))
    carry = checkpoint.restore_checkpoint(ckpt_dir, carry, step)
    if grown is not None:
        train_bank = grown
        log(f"resumed the grown bank ({int(bank_lib.num_rollouts(train_bank))} rollouts)")
    env_steps = int(carry.train.env_steps)
    rows, partial = rundir.rows_to_resume(rundir.read_metrics(os.path.join(run_dir, rundir.METRICS)), env_steps)
    rundir.MetricsLog(os.path.join(run_dir, rundir.METRICS), rows + ([partial] if partial else []), main).write()
    epoch, into = train_loop.position(env_steps, config.train.num_envs, config.train.steps_per_epoch)
    log(f"resumed from epoch {epoch}" + (f" and {into} steps into epoch {epoch + 1}" if into else "")
        + f" ({env_steps} env steps)")
    return carry, train_bank, rows, partial


def _finish(config, spec, loop, bank, bank_dir, run_dir, result, wall, record, t_start) -> None:
    """The final evaluation, eval.json and the exported policy of a finished run."""
    t = config.train
    t_eval = time.time()
    params = jax.device_get(loop.carry.train.actor_params)  # off the mesh: evaluation runs on one device
    if loop.grow_fn is not None:  # evaluated and exported with the experience it gathered
        bank = loop.bank
    if t.eval_episodes:
        results = final_evaluation(config, spec, bank, params, t.eval_episodes, t.seed)
    else:
        results = dict(skipped="eval_episodes 0")
    wall.update(eval_s=round(time.time() - t_eval, 1))
    export_bank = learners.of(config).export_bank
    if export_bank is not None:  # GC-TTT: the replay D its test-time training reads
        t_replay = time.time()
        bank = export_bank(config, spec, bank, params)
        wall["replay_s"] = round(time.time() - t_replay, 1)
    wall["total_s"] = round(time.time() - t_start, 1)
    results.update(suite=spec.name, env_steps=result.env_steps, bank_dir=bank_dir, wall=wall, **record)
    write_json(os.path.join(run_dir, "eval.json"), results)
    result.eval, result.policy_dir = results, os.path.join(run_dir, "policy")
    checkpoint.export_policy(result.policy_dir, params, config, bank, overwrite=True)


def _run_device(num_devices: int) -> str:
    count = f" x {num_devices}" if num_devices > 1 else ""
    procs = f" over {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return device_name() + count + procs


def write_run_config(config: EFNConfig, spec: EnvSpec, run_dir: str, record: dict) -> None:
    """config.json: the spec's identity, the config, the command and the device (atomically)."""
    write_json(os.path.join(run_dir, rundir.CONFIG), dict(spec.identity, config=config_lib.to_dict(config), **record))
