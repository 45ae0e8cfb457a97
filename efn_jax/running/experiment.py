"""The training pipeline a user calls from Python: the offline bank, residual SAC training, the final evaluation,
and the run directory they write (``train.py`` is a thin command line over it).

    import envs
    from efn_jax import config, learners
    from efn_jax.running import experiment

    spec = envs.spec("spatial")                              # or an EnvSpec for your own env and base policy
    result = experiment.train(config.get_preset("default"), spec, "runs/spatial")
    result.eval[learners.TRAINED]["success"], result.policy_dir   # the exported policy eval.py / load_policy read

An ``EnvSpec`` is everything the pipeline needs from an env family: a factory of batched auto-resetting envs
(brax-style, ``reset`` takes one key, ``obs`` are the frozen tokens, ``info`` holds ``task_id``,
``last_success``, ``last_steps``), the frozen base policy (``efn_jax.interface.BasePolicy``), the horizon and the
task ids. The library never imports ``envs``; the MJX suites build their spec with ``envs.spec``.

``train`` is a pipeline of stages, each in the module named for what it does: the offline bank's plan
(``efn_jax.memory.plan``, computed once and read by every stage that sizes the bank), every check before anything
is written (``check_run``: the run directory, ``rundir``; the bank, ``offline``; the memory, ``footprint``), then
the offline bank (``offline.prepare``) and what the run measures on it (``calibration``), config.json, the trainer
and its loop (``build``: resumed by ``rundir.resume``; reported by ``logs``), the epochs (``train_loop``, in chunks:
``chunks``; Ctrl-C: ``interrupts``), and the final evaluation and export (``finish``); all of ``efn_jax.running``.

A run directory holds bank/ (the offline bank, unless ``bank_dir`` puts it elsewhere), config.json (the config as it
trains, with what the run measured on its bank, the spec's identity, the command and the device: written once per
run, once the bank is measured and before the trainer writes anything; a directory holding its bank alone is a run
stopped before then, which starts over there and reuses the bank), metrics.jsonl, tb/ (TensorBoard), checkpoints/
(orbax, the whole training state for an exact resume), eval.json (the trained policy against the frozen base policy)
and policy/ (the exported policy, ``efn_jax.running.checkpoint.load_policy``). Every learner of
``config.method.learner`` goes through the same pipeline; a learner's own exported bank is its
``Learner.export_bank`` (GC-TTT's: its replay D, the offline bank and rollouts of the pre-trained policy).
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Callable

import jax

from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.interface import EnvSpec
from efn_jax.memory.plan import BankPlan, plan_bank
from efn_jax.running import calibration, footprint, logs, offline, rundir, train_loop
from efn_jax.running.build import check_groups, jit_epoch, make_loop, make_trainer
from efn_jax.running.calibration import derive_copy_distance, derive_residual
from efn_jax.running.finish import final_evaluation, finish
from efn_jax.running.interrupts import Interrupts
from efn_jax.running.logs import inapplicable_settings
from efn_jax.running.offline import offline_bank

# the stages' names a caller of the pipeline also reads from here
__all__ = ["TrainResult", "train", "check_run", "offline_bank", "make_trainer", "jit_epoch", "final_evaluation",
           "derive_residual", "derive_copy_distance", "inapplicable_settings"]


@dataclasses.dataclass
class TrainResult:
    status: str  # "done", "interrupted" or "nonfinite" (a loss became NaN/inf; the last state is checkpointed)
    epoch: int
    env_steps: int
    eval: dict | None = None  # the final evaluation (process 0 of a finished run)
    policy_dir: str | None = None
    message: str = ""


def check_arguments(config: EFNConfig, max_minutes: float | None, chunk_steps: int | None) -> None:
    if max_minutes is not None and not (isinstance(max_minutes, (int, float)) and 0 < max_minutes < math.inf):
        raise UsageError(f"max_minutes must be a positive finite number of minutes, got {max_minutes!r}")
    if chunk_steps is not None and not (isinstance(chunk_steps, int) and 1 <= chunk_steps):
        raise UsageError(f"chunk_steps must be a positive number of actor steps, got {chunk_steps!r}")


def check_run(config: EFNConfig, spec: EnvSpec, run_dir: str, bank_dir: str, resume: bool, num_devices: int,
              plan: BankPlan | None = None) -> tuple[rundir.Found, bool]:
    """Every check a run can fail before it writes anything: the run directory (what it holds against
    ``resume``), the resumed run's config and spec, the offline bank there (its origin; whether a collection
    fits), the training state's memory, and that the run directory can be written. The bank is sized by ``plan``
    (default: ``plan_bank``). Returns (what the run directory holds, whether the bank directory holds the bank to
    reuse)."""
    plan = plan_bank(config, spec) if plan is None else plan
    found = rundir.inspect(run_dir)
    rundir.check_start(found, resume)
    if resume:
        rundir.check_resumable(found.saved, config, spec.identity, run_dir)
        rundir.check_checkpoint(found)
    check_groups(config, spec)
    reuse = offline.check(config, spec, bank_dir, plan)
    footprint.check_training_fits(config, spec, num_devices, plan=plan)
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
    usual). An epoch runs as compiled chunks of ``chunk_steps`` actor steps (default: ``build.chunk_length``). A
    signal (``interrupts``, entered here; default one that raises ``KeyboardInterrupt`` on a second signal) stops at
    the next chunk boundary, checkpoints and returns ``status="interrupted"``; a non-finite loss checkpoints and
    returns "nonfinite"."""
    check_arguments(config, max_minutes, chunk_steps)
    main = jax.process_index() == 0  # multi-host: process 0 writes logs, evaluates and exports
    bank_dir, plan = bank_dir or offline.default_dir(run_dir), plan_bank(config, spec)
    found, reuse = check_run(config, spec, run_dir, bank_dir, resume, num_devices, plan)
    record = dict(command=command, device=logs.run_device(num_devices))
    log(f"run: {os.path.abspath(run_dir)}" + (f" (resuming from checkpoint {found.checkpoint})" if resume else ""))
    with interrupts or Interrupts() as stop:
        started = time.time()
        bank, bank_dir = offline.prepare(config, spec, bank_dir, reuse, write=main, log=log, interrupts=stop,
                                         plan=plan)
        wall = dict(bank_s=round(time.time() - started, 1))
        config = calibration.calibrate(config, spec, bank, log)
        if main:  # the config as trained, with what it measured on the bank (a resumed run's new length, command)
            rundir.write_config(config, spec, run_dir, record)
        logs.report_unused(config, log)
        loop = make_loop(config, spec, bank, run_dir, resume=resume, num_devices=num_devices,
                         chunk_steps=chunk_steps, stop=stop, max_minutes=max_minutes, main=main, log=log)
        status, message, wall["train_s"] = _run_epochs(loop)
        result = TrainResult(status, loop.epoch, int(loop.carry.train.env_steps),
                             message=message and f"{message} in {os.path.join(run_dir, rundir.CHECKPOINTS)}")
        if status == "done" and main:
            summary = dict(suite=spec.name, env_steps=result.env_steps, bank_dir=bank_dir, **record)
            result.eval = finish(config, spec, loop, bank, run_dir, summary, wall, started)
            result.policy_dir = os.path.join(run_dir, rundir.POLICY)
    return result


def _run_epochs(loop: train_loop.Loop) -> tuple[str, str, float]:
    """(status, message, seconds) of the loop's epochs on this process, compilation included."""
    started = time.time()
    try:
        status, message = train_loop.run(loop)
    finally:
        loop.writer.close()
    return status, message, round(time.time() - started, 1)
