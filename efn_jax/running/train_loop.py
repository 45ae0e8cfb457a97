"""The training run's epoch loop on the host: each logged epoch as compiled chunks (``efn_jax.running.chunks``), the
bank's growth between epochs, metrics.jsonl, TensorBoard and the progress bar, checkpoints, and the stops (Ctrl-C
at a chunk boundary, a non-finite loss, the wall-time budget).

Checkpoint step N holds the state at the end of epoch N, or, after a stop mid-epoch, part-way through epoch N: its
``env_steps`` say how far (``position``). The part of the epoch trained is logged as epoch N's row marked ``"partial"``
(``{"steps", "seconds"}``), which a resumed run merges into epoch N's row when it ends
(``efn_jax.running.rundir.rows_to_resume``), so that metrics.jsonl holds every epoch once. A resumed run trains exactly
the steps the stopped one had left.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable

from efn_jax.memory import bank as bank_lib
from efn_jax.running import chunks

LOSS_METRICS = ("critic_loss", "actor_loss", "alpha_loss", "mean_q", "entropy", "reward_train")
HOST_KEYS = ("epoch", "sps", "wall", "partial", "bank_admitted", "bank_rollouts", "grow_s")  # not a device metric


def first_nonfinite(metrics: dict) -> str | None:
    return next((name for name in LOSS_METRICS if name in metrics and not math.isfinite(metrics[name])), None)


def position(env_steps: int, num_envs: int, steps_per_epoch: int) -> tuple[int, int]:
    """(epochs finished, actor steps into the next one) of a carry at ``env_steps`` (summed over the envs)."""
    return divmod(int(env_steps) // num_envs, steps_per_epoch)


def part_of(row: dict | None) -> chunks.Part | None:
    """The ``chunks.Part`` a partial metrics row records (None for None)."""
    if row is None:
        return None
    info = row["partial"]
    return chunks.Part(int(info["steps"]), {k: v for k, v in row.items() if k not in HOST_KEYS},
                       float(info.get("seconds", 0.0)))


@dataclasses.dataclass
class Loop:
    """What the loop reads and updates. ``epoch_fn(carry, bank, num_steps)``: the jitted ``Trainer.epoch``;
    ``grow_fn(bank, carry) -> (bank, carry, admitted)`` or None; ``save(step, carry, bank)`` writes a checkpoint;
    ``metrics``: an ``efn_jax.running.rundir.MetricsLog``; ``writer``: TensorBoard's; ``stop``: an
    ``efn_jax.running.interrupts.Interrupts``."""

    config: Any
    epoch_fn: Callable
    carry: Any
    bank: Any
    epochs: int
    chunk: int
    save: Callable
    metrics: Any
    writer: Any
    stop: Any
    grow_fn: Callable | None = None
    partial: chunks.Part | None = None
    max_minutes: float | None = None
    main: bool = True
    log: Callable = print
    bar: Any = None
    compiled: set = dataclasses.field(default_factory=set)  # the chunk lengths run once (compiled)

    @property
    def epoch(self) -> int:
        t = self.config.train
        return position(int(self.carry.train.env_steps), t.num_envs, t.steps_per_epoch)[0]


def run(loop: Loop) -> tuple[str, str]:
    """Trains ``loop`` to ``loop.epochs`` epochs or a stop: (status, message), status "done", "interrupted" (a
    signal: checkpoint saved) or "nonfinite" (a loss became NaN/inf: checkpoint saved)."""
    t = loop.config.train
    started = time.time()
    try:
        while loop.epoch < loop.epochs:
            part = _chunks(loop)
            if part is None:
                return "interrupted", f"interrupted in epoch {loop.epoch + 1}; checkpoint saved"
            epoch = loop.epoch
            row = _finish_epoch(loop, part, epoch)
            bad = first_nonfinite(row)
            out_of_time = loop.max_minutes is not None and time.time() - started > 60 * loop.max_minutes
            if bad is not None or loop.stop.requested or epoch % t.checkpoint_every == 0 or epoch == loop.epochs \
                    or out_of_time:
                _save(loop, epoch)
            if bad is not None:
                return "nonfinite", f"{bad} became {row[bad]} at epoch {epoch}; checkpoint saved"
            if loop.stop.requested:
                return "interrupted", f"interrupted after epoch {epoch}; checkpoint saved"
            if out_of_time:
                _write(loop, f"max_minutes {loop.max_minutes} reached after epoch {epoch}")
                break
    finally:
        if loop.bar is not None:
            loop.bar.close()
    return "done", ""


def _save(loop: Loop, step: int) -> None:
    loop.save(step, loop.carry, loop.bank)
    loop.stop.unsaved(False)


def _write(loop: Loop, text: str) -> None:
    (loop.bar.write if loop.bar is not None else loop.log)(text)


def _chunks(loop: Loop) -> chunks.Part | None:
    """Runs the rest of the current epoch chunk by chunk: its merged ``Part``, or None where a signal stopped it
    part-way (the partial row and a checkpoint under the epoch's step are then written)."""
    t = loop.config.train
    parts = [loop.partial] if loop.partial is not None else []
    left = chunks.plan(t.steps_per_epoch - (loop.partial.steps if loop.partial else 0), loop.chunk)
    for i, n in enumerate(left):
        first = n not in loop.compiled
        if first:
            loop.log(f"train: compiling a chunk of {n} actor steps x {t.num_envs} envs (its first run includes "
                     "compilation: minutes on a CPU)")
        t0 = time.time()
        loop.carry, metrics = loop.epoch_fn(loop.carry, loop.bank, n)
        metrics = {k: float(v) for k, v in metrics.items()}
        parts.append(chunks.Part(n, metrics, time.time() - t0))
        loop.stop.unsaved(True)
        if loop.bar is not None:
            loop.bar.update(n * t.num_envs)
        if first:
            loop.compiled.add(n)
            loop.log(f"train: compiled and ran the first chunk of {n} steps in {time.time() - t0:.0f}s")
            _open_bar(loop)  # from here on: its rate and ETA leave the compilation out
        if loop.stop.requested and i < len(left) - 1:
            part = chunks.merge(parts)
            step = loop.epoch + 1
            loop.metrics.add(dict(part.metrics, epoch=step, wall=time.time(),
                                  partial=dict(steps=part.steps, seconds=round(part.seconds, 3))))
            _save(loop, step)
            loop.partial = part
            return None
    loop.partial = None
    return chunks.merge(parts)


def _open_bar(loop: Loop) -> None:
    """The progress bar, opened after the first compiled chunk so that its rate and ETA leave compilation out."""
    if loop.bar is not None or not loop.main:
        return
    from tqdm import tqdm

    t = loop.config.train
    epoch_steps = t.num_envs * t.steps_per_epoch
    loop.bar = tqdm(total=loop.epochs * epoch_steps, initial=int(loop.carry.train.env_steps), unit="step",
                    unit_scale=True, dynamic_ncols=True, desc="train")


def _finish_epoch(loop: Loop, part: chunks.Part, epoch: int) -> dict:
    """The epoch's row (its merged chunks, the bank's growth) logged to metrics.jsonl, TensorBoard, the bar and
    every ``log_every`` epochs a line."""
    t = loop.config.train
    row = dict(part.metrics, epoch=epoch, sps=part.steps * t.num_envs / max(part.seconds, 1e-9), wall=time.time())
    if loop.grow_fn is not None:
        t_grow = time.time()
        loop.bank, loop.carry, admitted = loop.grow_fn(loop.bank, loop.carry)
        row.update(bank_admitted=float(admitted), bank_rollouts=float(bank_lib.num_rollouts(loop.bank)),
                   grow_s=time.time() - t_grow)
    loop.metrics.add(row)
    for k, v in row.items():
        loop.writer.add_scalar(k, v, int(row["env_steps"]))
    if loop.bar is not None:
        loop.bar.set_postfix(sps=f"{row['sps']:.0f}", success=f"{row['success_rate']:.2f}",
                             r=f"{row['reward_train']:.3f}", q=f"{row['mean_q']:.2f}")
    if loop.main and epoch % t.log_every == 0:  # "reward": what the critic learns from (reward_train)
        _write(loop, f"epoch {epoch}/{loop.epochs} steps {int(row['env_steps'])} sps {row['sps']:.0f} "
                     f"success {row['success_rate']:.3f} reward {row['reward_train']:.4f} q {row['mean_q']:.3g} "
                     f"alpha {row['alpha']:.3g} critic {row['critic_loss']:.3g} residual {row['residual_norm']:.3f}"
                     + (f" teacher {row['teacher_loss']:.3g}" if loop.config.sac.teacher_weight > 0 else "")
                     + (f" bank {int(row['bank_rollouts'])} (+{int(row['bank_admitted'])})"
                        if loop.grow_fn else ""))
    return row
