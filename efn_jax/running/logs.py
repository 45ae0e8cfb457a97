"""What a training run reports besides metrics.jsonl (``efn_jax.running.rundir``): the settings it does not read,
the device it runs on, the plan of its epochs, and TensorBoard (process 0 only)."""
from __future__ import annotations

import math
import os
from typing import Callable

import jax

from efn_jax.config import EFNConfig
from efn_jax.learning.sharding import device_name, tree_nbytes

TENSORBOARD = "tb"  # the run directory's TensorBoard folder


class NullWriter:
    """Stands in for the TensorBoard writer on the processes other than 0 of a multi-host run."""

    def add_scalar(self, *args, **kwargs):
        pass

    def close(self):
        pass


def tensorboard(run_dir: str, main: bool, purge_step: int | None = None):
    """TensorBoard's writer under ``<run_dir>/tb`` on process 0 (``NullWriter`` elsewhere); ``purge_step``: a resumed
    run's first step, from which the events of the stopped run are dropped."""
    if not main:
        return NullWriter()
    from tensorboardX import SummaryWriter

    return SummaryWriter(os.path.join(run_dir, TENSORBOARD), purge_step=purge_step)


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


def report_unused(config: EFNConfig, log: Callable = print) -> None:
    for note in inapplicable_settings(config):
        log(f"not used by this run: {note}")


def run_device(num_devices: int) -> str:
    """The devices a run trains on, for its config.json and eval.json."""
    count = f" x {num_devices}" if num_devices > 1 else ""
    procs = f" over {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return device_name() + count + procs


def report_groups(config: EFNConfig, bank, placement: str, num_devices: int, log: Callable = print) -> None:
    """The data-parallel groups, where there are several, and where the bank lives."""
    t = config.train
    if t.groups > 1:
        log(f"data parallel: {t.groups} groups of {t.num_envs // t.groups} envs (batch "
            f"{config.sac.batch_size // t.groups} each) on {num_devices} device(s); bank "
            f"{tree_nbytes(bank) / 2**20:.0f} MiB {placement}")


def report_epochs(config: EFNConfig, chunk: int, log: Callable = print) -> None:
    t = config.train
    log(f"train: {epochs(config)} epochs of {t.steps_per_epoch} actor steps x {t.num_envs} envs, each run in chunks "
        f"of {chunk} steps (chunk_steps)")


def epochs(config: EFNConfig) -> int:
    """The epochs ``train.total_steps`` takes (the last one whole)."""
    t = config.train
    return math.ceil(t.total_steps / (t.num_envs * t.steps_per_epoch))
