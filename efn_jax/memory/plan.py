"""What a training run's offline bank holds, computed in one place from the config and the env spec: the memory
check before anything is built (``efn_jax.running.footprint``) and the collection (``efn_jax.running.offline``)
read the same ``BankPlan``."""
from __future__ import annotations

import dataclasses

from efn_jax.memory import demos


@dataclasses.dataclass(frozen=True)
class BankPlan:
    """``rollouts`` collected into the bank: base-policy rollouts (``demos`` None), or the site demonstrations
    ``demos`` {(task, site): count} (App. C.1; ``bank.demo_levels`` by site); ``room``, the free slots for the
    policy's own successes where the bank grows in training."""

    rollouts: int
    room: int = 0
    demos: dict | None = None

    @property
    def slots(self) -> int:
        """The bank's rollout slots: one per collected rollout and per free slot (at least one)."""
        return max(self.rollouts + self.room, 1)

    @property
    def envs_at_once(self) -> int:
        """The envs that collect at once: every base rollout in one batch, demonstrations in waves."""
        if self.demos is None:
            return self.rollouts
        return demos.wave_size(self.demos) if self.rollouts else 0


def plan_bank(config, spec) -> BankPlan:
    """The offline bank ``config.bank`` asks for on ``spec``: ``rollouts_per_task`` base rollouts per task and
    site, or ``demo_levels`` demonstrations by site with room for ``grow_cap`` of the policy's own per task and site
    when the bank grows."""
    b = config.bank
    if b.source != "demos":
        return BankPlan(b.rollouts_per_task * len(spec.task_ids) * spec.num_sites)
    need = demos.levels(spec, b.demo_levels)
    room = b.grow_cap * len(spec.task_ids) * spec.num_sites if b.grow else 0
    return BankPlan(sum(need.values()), room, need)
