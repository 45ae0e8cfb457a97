"""Epochs as compiled chunks (efn_jax.running.chunks): the chunk lengths, and chunk metrics merged into what one
whole-epoch ``Trainer.epoch`` reports (its per-step means, sums and per-episode rates)."""
import numpy as np
import pytest

from efn_jax.running import chunks


def test_the_plan_covers_the_steps_with_one_length_and_a_remainder():
    assert chunks.plan(50, 5) == [5] * 10 and chunks.plan(50, 50) == [50]
    assert chunks.plan(23, 5) == [5, 5, 5, 5, 3] and chunks.plan(0, 5) == []
    with pytest.raises(ValueError):
        chunks.plan(5, 0)


def test_the_automatic_chunk_is_the_epoch_on_an_accelerator_and_a_few_seconds_of_cpu():
    assert chunks.auto_chunk_steps(50, 256, "gpu") == 50
    assert chunks.auto_chunk_steps(50, 256, "cpu") == 1  # one actor step of 256 MJX envs is already seconds
    assert chunks.auto_chunk_steps(5, 8, "cpu") == 5  # the smoke preset's epoch is one chunk
    assert chunks.auto_chunk_steps(50, 16, "cpu") == 5  # the largest divisor within the budget: one program
    assert chunks.auto_chunk_steps(7, 1, "cpu") == 7


def epoch_metrics(logs: dict) -> dict:
    """What ``Trainer.epoch`` returns for per-step logs (one group): means over the steps, the sums, the rates
    from the sums, the counters' last values."""
    out = {k: float(np.mean(v)) for k, v in logs.items()}
    out.update({k: float(np.sum(logs[k])) for k in chunks.SUMS})
    out["success_rate"] = out["successes"] / max(out["episodes"], 1.0)
    out["episode_length"] = out["episode_steps"] / max(out["episodes"], 1.0)
    out.update({k: float(logs[k][-1]) for k in chunks.LAST})
    return out


def test_merged_chunks_report_the_whole_epoch():
    rng = np.random.default_rng(0)
    steps = 12
    logs = dict(critic_loss=rng.normal(size=steps), reward_raw=rng.normal(size=steps),
                episodes=rng.integers(0, 4, steps).astype(float), successes=rng.integers(0, 2, steps).astype(float),
                episode_steps=rng.integers(0, 90, steps).astype(float),
                env_steps=np.arange(1, steps + 1) * 8.0, grad_steps=np.arange(1, steps + 1) * 1.0)
    whole = epoch_metrics(logs)
    parts, at = [], 0
    for n in (5, 5, 2):
        parts.append(chunks.Part(n, epoch_metrics({k: v[at:at + n] for k, v in logs.items()}), 0.5))
        at += n
    merged = chunks.merge(parts)
    assert merged.steps == steps and merged.seconds == 1.5 and set(merged.metrics) == set(whole)
    for k in whole:
        assert merged.metrics[k] == pytest.approx(whole[k], rel=1e-12), k
    # merging is associative: a partial epoch's merged part merges on with the rest (a resumed epoch)
    again = chunks.merge([chunks.merge(parts[:2]), parts[2]])
    assert again.metrics == pytest.approx(merged.metrics, rel=1e-12)
