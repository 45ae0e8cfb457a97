"""The interfaces a user's env and frozen policy implement to plug into efn_jax.

``Shapes`` are the sizes of the latent interface (SPEC "The latent interface"), which a base policy states as its
``.shapes`` and every config holds as its ``shapes`` section (``efn_jax.config`` re-exports it). ``BasePolicy`` is
the latent interface a frozen base policy exposes to EFN: wrap your own frozen policy (a real VLA) by implementing
these four pure, jittable functions over one env's state; everything in efn_jax (bank, retrieval, act, training,
eval) only talks to this interface. ``EnvSpec`` is what the pipeline (``efn_jax.running.experiment``,
``efn_jax.evaluation.pipeline``) needs from an env family; ``envs.spec`` builds the MJX suites' own.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol

import jax

from efn_jax.errors import UsageError, check_fields


@dataclasses.dataclass(frozen=True)
class Shapes:
    """The latent interface of the frozen base policy (SPEC "The latent interface")."""

    num_tokens: int = 16  # L: visual/scene tokens per frame
    token_dim: int = 64  # C: channels per token (= key size d_k)
    action_tokens: int = 4  # T_a: latent action tokens per decision
    action_dim: int = 16  # D_a: channels per latent action token
    instruction_dim: int = 384  # D_l: instruction embedding (MiniLM-L6 gives 384)

    def __post_init__(self):
        check_fields("shapes", self, ((name, lambda v: v >= 1, ">= 1") for name in
                                      ("num_tokens", "token_dim", "action_tokens", "action_dim", "instruction_dim")))

    @property
    def token_shape(self) -> tuple[int, int]:
        return (self.num_tokens, self.token_dim)

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.action_tokens, self.action_dim)


class BasePolicy(Protocol):
    """A policy whose action head is a fixed linear codec may also say how far it moves the control per latent unit,
    ``control_gain`` (control units per latent unit, where it does not clip): the residual's bound is then converted
    at it rather than at the head's Jacobian measured on the offline bank (``efn_jax.learning.residual``)."""

    def tokens(self, state: Any) -> jax.Array:
        """F_t [L, C]: frozen visual/scene token features of the current frame."""

    def instruction(self, task_id: jax.Array) -> jax.Array:
        """l [D_l]: the frozen instruction embedding of the episode's task."""

    def latent_action(self, state: Any, rng: jax.Array) -> jax.Array:
        """a0_t [T_a, D_a]: the base policy's latent action tokens."""

    def decode(self, latent: jax.Array) -> jax.Array:
        """The frozen action head: latent tokens [T_a, D_a] -> env control."""


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """What the pipeline needs from an env family (a suite of tasks with its frozen base policy)."""

    name: str  # e.g. "spatial"
    make_env: Callable[[int], Any]  # num_envs -> batched auto-resetting env whose reset takes one key
    policy: Any  # the frozen base policy (a BasePolicy) with ``.shapes`` (token_shape, action_shape, instruction_dim)
    horizon: int  # the longest episode of its tasks, in decisions
    num_task_ids: int  # size of the task-id space (the bank counts rollouts per task id)
    task_ids: tuple[int, ...]  # the task ids its episodes draw
    task_names: tuple[str, ...]  # their names, in the same order
    identity: dict  # JSON-able: what makes its episodes what they are (version, suite, physics, ...)
    splits_into_groups: bool = True  # False: one env batch cannot be split into data-parallel groups
    # Deployment sites its episodes draw from (``info['site']``, e.g. envs' ``sites`` option): retrieval keeps to an
    # episode's own site, and the offline bank collects ``rollouts_per_task`` per task and site. 1: one scene.
    num_sites: int = 1
    # The first site of that range: its sites are first_site .. first_site + num_sites - 1.
    first_site: int = 0
    # A frozen controller that sees what the base policy cannot (at a deployment site, where objects really are):
    # ``demonstrator(state, rng) -> latent action [T_a, D_a]`` in the base policy's latent space, whose successful
    # episodes are the site demonstrations of ``efn_jax.memory.demos``. None: the env family has none.
    demonstrator: Callable[[Any, jax.Array], jax.Array] | None = None
    # ``relation_token(state) -> int32``: the index of the token that holds the current target's relation to the
    # gripper (the evaluation's retrieval-quality report compares it in the current and the retrieved frame). None:
    # the tokens name no such entity.
    relation_token: Callable[[Any], jax.Array] | None = None

    def check_shapes(self, config, what: str) -> None:
        """``config``'s token, action and instruction shapes must be the ones this spec's base policy produces."""
        s, p = config.shapes, self.policy.shapes
        got = (tuple(s.token_shape), tuple(s.action_shape), s.instruction_dim)
        want = (tuple(p.token_shape), tuple(p.action_shape), p.instruction_dim)
        if got != want:
            raise UsageError(f"{what} was built for tokens {got[0]}, actions {got[1]}, instructions {got[2]}; the "
                             f"{self.name!r} base policy gives {want[0]}, {want[1]}, {want[2]}")
