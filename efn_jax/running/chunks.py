"""A logged training epoch run as several compiled chunks: ``Trainer.epoch`` called with a smaller static
``num_steps`` a few times, so that the host gets control back (to stop on Ctrl-C, to show progress) every few
seconds on a CPU, where one epoch of the default budget takes minutes. On an accelerator a chunk is the whole
epoch.

    chunk = chunks.auto_chunk_steps(config.train, platform)      # or the user's --chunk_steps
    parts = []
    for n in chunks.plan(steps_per_epoch, chunk):                 # [chunk, chunk, ..., remainder]
        carry, metrics = epoch_fn(carry, bank, n)
        parts.append(chunks.Part(n, host_floats(metrics), seconds))
    row = chunks.merge(parts)                                     # the epoch's metrics, as one whole-epoch call

The chunks run the same steps on the same carry as one whole-epoch call; only XLA's compilation of the two programs
differs (float rounding). Each distinct chunk length compiles once.
"""
from __future__ import annotations

from typing import NamedTuple

SUMS = ("episodes", "successes", "episode_steps")  # summed over the steps of an epoch (``Trainer.epoch``)
LAST = ("env_steps", "grad_steps")  # counters: the value after the epoch's last step
RATES = {"success_rate": "successes", "episode_length": "episode_steps"}  # per episode, from the sums
CPU_CHUNK_ENV_STEPS = 128  # on a CPU a chunk takes at most about this many env steps (num_envs x actor steps)


class Part(NamedTuple):
    """One chunk's result: its actor steps, its metrics (host floats: means over its steps, ``SUMS`` summed) and
    its wall time."""

    steps: int
    metrics: dict
    seconds: float


def divisors_up_to(n: int, most: int) -> int:
    """The largest divisor of ``n`` that is at most ``most`` (at least 1)."""
    return max(d for d in range(1, max(1, min(n, most)) + 1) if n % d == 0)


def auto_chunk_steps(steps_per_epoch: int, num_envs: int, platform: str) -> int:
    """The chunk length when none is given: the whole epoch on an accelerator; on a CPU the largest divisor of
    ``steps_per_epoch`` whose chunk takes at most ``CPU_CHUNK_ENV_STEPS`` env steps (one actor step at least), so
    that every chunk is one program."""
    if platform != "cpu":
        return steps_per_epoch
    return divisors_up_to(steps_per_epoch, CPU_CHUNK_ENV_STEPS // max(1, num_envs))


def plan(steps: int, chunk: int) -> list[int]:
    """The chunk lengths that make ``steps`` actor steps: ``chunk`` as often as it fits, then the remainder (a
    resumed partial epoch, or a chunk length that does not divide the epoch)."""
    if steps < 0 or chunk < 1:
        raise ValueError(f"plan: steps ({steps}) must be >= 0 and chunk ({chunk}) >= 1")
    full, rest = divmod(steps, chunk)
    return [chunk] * full + ([rest] if rest else [])


def merge(parts: list[Part]) -> Part:
    """The parts of one epoch (or of its first part) as one: means weighted by their steps, ``SUMS`` summed,
    ``RATES`` recomputed from the sums, ``LAST`` the last part's; steps and seconds added."""
    if not parts:
        raise ValueError("merge: no parts")
    steps = sum(p.steps for p in parts)
    keys = list(parts[-1].metrics)
    out = {}
    for k in keys:
        values = [(p.steps, p.metrics[k]) for p in parts if k in p.metrics]
        if k in LAST:
            out[k] = values[-1][1]
        elif k in SUMS:
            out[k] = sum(v for _, v in values)
        else:
            weight = sum(n for n, _ in values)
            out[k] = sum(n * v for n, v in values) / max(weight, 1)
    for rate, total in RATES.items():
        if total in out and "episodes" in out:
            out[rate] = out[total] / max(out["episodes"], 1.0)
    return Part(steps, out, sum(p.seconds for p in parts))
