"""Building a training run's trainer: the data-parallel trainer with its bank placed (``make_trainer``), its
compiled epoch (``jit_epoch``), and the epoch loop over them (``make_loop``: the initial or resumed carry, the
bank's growth, checkpoints, metrics.jsonl and TensorBoard), as ``efn_jax.running.train_loop`` runs it."""
from __future__ import annotations

import os
from typing import Callable

import jax

from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.interface import EnvSpec
from efn_jax.learning.sharding import choose_bank_placement, make_mesh
from efn_jax.running import checkpoint, chunks, logs, rundir, train_loop
from efn_jax.running.parallel import ParallelTrainer
from efn_jax.running.trainer import teacher_for


def check_groups(config: EFNConfig, spec: EnvSpec) -> None:
    """The data-parallel groups the spec and the config allow, and the shapes the spec's base policy gives."""
    t = config.train
    if not spec.splits_into_groups and t.groups > 1:
        raise UsageError(f"{spec.name!r} trains one group on one device; got {t.groups} groups")
    if config.bank.grow and t.groups > 1:
        raise UsageError(f"a bank that grows in training (bank.grow) needs one data-parallel group; got {t.groups}")
    spec.check_shapes(config, f"config {config.name!r}")


def make_trainer(config: EFNConfig, spec: EnvSpec, bank, num_devices: int = 1):
    """(ParallelTrainer over ``num_devices`` with ``config.train.groups`` groups, the bank placed for it, the
    placement)."""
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


def chunk_length(config: EFNConfig, chunk_steps: int | None) -> int:
    """The actor steps of one compiled chunk: ``chunk_steps`` (at most an epoch), else ``chunks.auto_chunk_steps``
    for the first local device's platform."""
    t = config.train
    if chunk_steps is not None:
        return min(chunk_steps, t.steps_per_epoch)
    return chunks.auto_chunk_steps(t.steps_per_epoch, t.num_envs // t.groups, jax.local_devices()[0].platform)


def grow_function(config: EFNConfig, trainer, bank):
    """The jitted growth of the training bank by the policy's own successes between epochs (``bank.grow``), or
    None. The offline bank's rollouts come first, the policy's own after them."""
    if not config.bank.grow:
        return None
    first_own = int(bank.num_inserted)
    return jax.jit(lambda b, c: trainer.trainer.grow_bank(b, c, first_own), donate_argnums=(0, 1))


def make_loop(config: EFNConfig, spec: EnvSpec, bank, run_dir: str, *, resume: bool, num_devices: int,
              chunk_steps: int | None, stop, max_minutes: float | None, main: bool,
              log: Callable = print) -> train_loop.Loop:
    """The trainer, its initial (or restored, ``rundir.resume``) carry and bank, metrics.jsonl (truncated to the
    checkpoint a resumed run continues from), TensorBoard and the checkpoint writer, as a ``train_loop.Loop``."""
    trainer, train_bank, placement = make_trainer(config, spec, bank, num_devices)
    logs.report_groups(config, bank, placement, num_devices, log)
    ckpt_dir = os.path.abspath(os.path.join(run_dir, rundir.CHECKPOINTS))
    carry = jax.jit(trainer.init)(trainer.replicate(jax.random.key(config.train.seed)), train_bank)
    rows, partial = [], None
    if resume:
        carry, train_bank, rows, partial = rundir.resume(config, run_dir, carry, train_bank, main, log)
    grow_fn = grow_function(config, trainer, bank)

    def save(step, carry, train_bank):
        checkpoint.save_checkpoint(ckpt_dir, step, carry, replace=True)
        if grow_fn is not None and main:  # the grown bank is saved beside the checkpoint it belongs to
            rundir.save_grown_bank(jax.device_get(train_bank), run_dir, step)

    chunk = chunk_length(config, chunk_steps)
    logs.report_epochs(config, chunk, log)
    writer = logs.tensorboard(run_dir, main, int(carry.train.env_steps) + 1 if resume else None)
    metrics = rundir.MetricsLog(os.path.join(run_dir, rundir.METRICS), rows, main)
    return train_loop.Loop(config, jit_epoch(trainer), carry, train_bank, logs.epochs(config), chunk, save, metrics,
                           writer, stop, grow_fn=grow_fn, partial=train_loop.part_of(partial),
                           max_minutes=max_minutes, main=main, log=log)
