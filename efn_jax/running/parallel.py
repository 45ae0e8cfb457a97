"""Data-parallel training over the devices of a mesh: G groups, one ``Trainer`` program per group.

``config.train.groups`` = G logical groups; each owns ``num_envs / G`` envs and its own replay buffer (capacity
``replay_capacity / G``) and samples ``batch_size / G`` transitions per gradient step. The critic, actor and
temperature gradients are averaged over all groups before the one (replicated) optimizer update, so every
group holds the same parameters; the reward statistics and the metrics are reduced over all groups too.

The program is ``shard_map`` over the mesh axis ``DATA`` of ``vmap`` (axis ``GROUP``) over the G / devices groups
each device holds (no vmap where a device holds one group), around the unchanged ``Trainer`` methods
(``Trainer.axis_name = (GROUP, DATA)``, or ``(DATA,)``, turns their reductions on). The only difference between G
groups on one device and on G devices is then the order in which the group means are summed (float rounding).
With G = 1 every call goes to the plain ``Trainer``: the numbers, carry layout and checkpoints of one device.

Layout of the carry (``Carry``): ``env``, ``replay`` and ``train.rng`` (one key per group) carry a leading group
axis ``[G, ...]`` sharded ``P(DATA)``; everything else in ``train`` (parameters, optimizer states, log alpha,
reward statistics, counters) is replicated. The bank is replicated or row-sharded (``efn_jax.learning.sharding``).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from efn_jax.config import EFNConfig
from efn_jax.learning import sac
from efn_jax.learning.sharding import DATA, bank_specs, put
from efn_jax.running.trainer import Carry, Trainer

GROUP = "group"  # the vmap axis over the groups one device holds
AXES = (GROUP, DATA)


def group_config(config: EFNConfig) -> EFNConfig:
    """The config one of ``config.train.groups`` groups trains with: its share of the envs, batch and replay."""
    g, s, t = config.train.groups, config.sac, config.train
    if s.batch_size % g:
        raise ValueError(f"groups ({g}) must divide batch_size ({s.batch_size})")
    if s.replay_capacity // g < t.num_envs // g:
        raise ValueError(f"replay_capacity / groups ({s.replay_capacity // g}) is below one actor step of a group "
                         f"({t.num_envs // g} envs)")
    return config.replace(train=dict(num_envs=t.num_envs // g, groups=1),
                          sac=dict(batch_size=s.batch_size // g, replay_capacity=s.replay_capacity // g))


def _map_axes(f, tree, axes):
    """``f`` on the leaves of ``tree`` under a 0 of the prefix tree ``axes`` (0 or None, as vmap's in_axes)."""
    leaf = lambda a, t: t if a is None else jax.tree.map(f, t)
    return jax.tree.map(leaf, axes, tree, is_leaf=lambda x: x is None)


@dataclasses.dataclass(frozen=True)
class ParallelTrainer:
    """``Trainer.init``/``Trainer.epoch`` over ``config.train.groups`` groups on ``mesh``.

    ``env``: a batched env of ONE group's envs (``num_envs / groups``) and ``policy`` its base policy.
    ``bank_sharded``: the bank's rows are split over the mesh (``efn_jax.learning.sharding.choose_bank_placement``).
    Pass banks through ``place_bank`` first. Jit ``epoch`` with ``static_argnums=2`` as ``Trainer.epoch``."""

    config: EFNConfig
    env: Any
    policy: Any
    mesh: Mesh
    bank_sharded: bool = False
    horizon: int | None = None  # the env's longest episode (``Trainer.horizon``, for a bank that grows in training)
    teacher: Any = None  # ``Trainer.teacher``

    def __post_init__(self):
        devices = self.mesh.devices.size
        if self.groups % devices:
            raise ValueError(f"groups ({self.groups}) must be a multiple of the number of devices ({devices})")
        if self.bank_sharded and self.groups == 1:
            raise ValueError("a sharded bank needs groups > 1")
        group_config(self.config)  # raises on sizes that do not split, and on a replay below one actor step

    @property
    def groups(self) -> int:
        return self.config.train.groups

    @property
    def num_envs(self) -> int:
        return self.config.train.num_envs

    @property
    def local_groups(self) -> int:
        """Groups per device."""
        return self.groups // self.mesh.devices.size

    @property
    def trainer(self) -> Trainer:
        """The per-group trainer (with one group: the plain ``Trainer`` of all envs)."""
        if self.groups == 1:
            return Trainer(self.config, self.env, self.policy, horizon=self.horizon, teacher=self.teacher)
        axes = AXES if self.local_groups > 1 else (DATA,)
        return Trainer(group_config(self.config), self.env, self.policy, axis_name=axes,
                       bank_axis=DATA if self.bank_sharded else None, teacher=self.teacher)

    # ------------------------------------------------------------------ placement
    def _bank_specs(self, bank):
        return bank_specs(bank, self.bank_sharded)

    def place_bank(self, bank):
        """The bank on the mesh (replicated or row-sharded); unchanged with one group."""
        return bank if self.groups == 1 else put(bank, self._bank_specs(bank), self.mesh)

    def replicate(self, tree):
        """``tree`` replicated on the mesh (e.g. the init key under ``jax.distributed``); unchanged with one group."""
        return tree if self.groups == 1 else put(tree, P(), self.mesh)

    @staticmethod
    def _layout(carry: Carry, grouped, shared) -> Carry:
        """A prefix tree of ``carry``: ``grouped`` on the arrays with a group axis, ``shared`` on the rest."""
        train = carry.train.replace(**{f.name: shared for f in dataclasses.fields(sac.TrainingState)})
        return Carry(train.replace(rng=grouped), grouped, grouped)

    def carry_specs(self, carry: Carry) -> Carry:
        return self._layout(carry, P(DATA), P())

    def carry_shardings(self, carry: Carry) -> Carry:
        return jax.tree.map(lambda s: NamedSharding(self.mesh, s), self.carry_specs(carry),
                            is_leaf=lambda x: isinstance(x, P))

    def _spmd(self, fn, in_axes, in_specs, out_axes, out_specs):
        """``fn`` once per group: vmap over each device's groups inside shard_map over the mesh (with one group
        per device, the group axis is dropped instead: the device runs exactly the one-group program)."""
        if self.local_groups > 1:
            per_device = jax.vmap(fn, in_axes=in_axes, out_axes=out_axes, axis_name=GROUP)
        else:
            per_device = lambda *args: _map_axes(lambda x: x[None], fn(*_map_axes(lambda x: x[0], args, in_axes)),
                                                 out_axes)
        # check_vma off: it does not yet type collectives over a vmap axis inside shard_map; vmap's own
        # out_axes=None checks that the replicated outputs do not vary over a device's groups, and the
        # 1-device == N-device test (tests/test_parallel.py) that they do not vary over devices.
        return jax.shard_map(per_device, mesh=self.mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)

    # ------------------------------------------------------------------ training
    def init(self, rng, bank) -> Carry:
        """As ``Trainer.init``: one set of parameters, and per group its envs, retrieval and empty replay."""
        if self.groups == 1:
            return self.trainer.init(rng, bank)
        trainer, g = self.trainer, self.groups
        env_rng, state_rng, obs_rng, replay_rng = jax.random.split(rng, 4)
        ts = sac.init_training_state(trainer.config, state_rng, trainer.learner.networks_memory(trainer.config))

        def group(env_key, obs_key, replay_key, bank):
            env_state = self.env.reset(env_key)
            return trainer._env_carry(bank, env_state, obs_key), trainer.replay_buffer.init(replay_key)

        keys = [jax.random.split(k, g) for k in (env_rng, obs_rng, replay_rng)]
        run = self._spmd(group, (0, 0, 0, None), (P(DATA),) * 3 + (self._bank_specs(bank),), 0, P(DATA))
        env_carry, replay = run(*keys, bank)
        carry = Carry(ts.replace(rng=jax.random.split(ts.rng, g)), env_carry, replay)
        return jax.lax.with_sharding_constraint(carry, self.carry_shardings(carry))

    def epoch(self, carry: Carry, bank, num_steps: int):
        """``Trainer.epoch`` of every group at once; the metrics are over all groups."""
        if self.groups == 1:
            return self.trainer.epoch(carry, bank, num_steps)
        axes = self._layout(carry, 0, None)
        run = self._spmd(lambda c, b: self.trainer.epoch(c, b, num_steps), (axes, None),
                         (self.carry_specs(carry), self._bank_specs(bank)), (axes, None),
                         (self.carry_specs(carry), P()))
        return run(carry, bank)
