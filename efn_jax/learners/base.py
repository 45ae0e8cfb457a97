"""The learner interface: what one learner adds to the shared pieces of the pipeline.

Every learner trains in the same loop (``efn_jax.running.trainer.Trainer``: the frozen base policy, the env step,
the replay and SAC's losses in ``efn_jax.learning.sac``) and is scored in the same compiled rollout
(``efn_jax.evaluation.evaluator``). What differs is declared once, in its own module of this package:

* its declaration (``efn_jax.config.learners.Declaration``): its name, the inputs its networks read, the settings
  ``train.py --method`` applies, its table label, whether it retrieves and grows the bank;
* its inputs: ``context`` builds the networks' ``Context`` from the frame, a0, the retrieved row and the previous
  step; ``bank_memory`` the bank's rows as a network part of its own reads them (R2A), ``dummy_memory`` a zero one
  for initialising that part;
* its frozen policy: ``frozen`` is the trained policy as a controller (``efn_jax.learning.controllers``' protocol)
  and ``memory`` that controller's carry; ``branch`` its row of the evaluation rollout (a ``controllers.Branch``:
  the controller, the ``prepare`` it runs before the episodes, as GC-TTT's test-time training, and its memory),
  ``export_args`` the arrays that row takes, ``export_bank`` the bank saved with the policy.

``efn_jax.learners`` maps each ``config.method.learner`` name to its ``Learner``. A learner outside the package is
one module defining such a record, named by an entry point (``efn_jax.config.learners``): it imports this module
and the layers below, never the registry.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

from efn_jax.config.learners import Declaration
from efn_jax.learning.act import broadcast_instruction
from efn_jax.learning.controllers import Branch


def _params(baseline) -> Any:
    return baseline.params


def _no_memory(config, num_envs: int):
    return None


@dataclasses.dataclass(frozen=True)
class Learner:
    declaration: Declaration
    # (config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None, instruction=None,
    #  memory=None, site=None) -> networks.Context
    context: Callable
    frozen: Callable  # (policy, config, params, bank) -> controller
    memory: Callable = _no_memory  # (config, num_envs) -> the frozen controller's initial carry (None: it keeps none)
    # (policy, config, args, bank, num_envs) -> controllers.Branch; None: the frozen controller and its memory
    branch: Callable | None = None
    export_args: Callable = _params  # evaluator.Baseline -> the arrays its branch takes as ``args``
    bank_memory: Callable | None = None  # (config, bank) -> the rows its networks read (``Context.memory``)
    dummy_memory: Callable | None = None  # config -> a zero ``bank_memory``, to initialise its networks
    export_bank: Callable | None = None  # (config, spec, bank, params) -> the bank exported with its policy

    @property
    def name(self) -> str:
        return self.declaration.name

    def frozen_branch(self, policy, config, params, bank, num_envs: int) -> Branch:
        """The frozen controller of a policy ``params`` trained as this learner, with its initial memory."""
        return Branch(self.frozen(policy, config, params, bank), memory=self.memory(config, num_envs))

    def evaluation_branch(self, policy, config, args, bank, num_envs: int) -> Branch:
        """This learner's row in the evaluation rollout."""
        if self.branch is None:
            return self.frozen_branch(policy, config, args, bank, num_envs)
        return self.branch(policy, config, args, bank, num_envs)

    def networks_memory(self, config, bank=None):
        """What its networks read as ``Context.memory``: the bank's rows (``bank_memory``), or with ``bank`` None the
        zero rows that initialise them (``dummy_memory``); None for a learner whose networks read none."""
        if self.bank_memory is None:
            return None
        return self.dummy_memory(config) if bank is None else self.bank_memory(config, bank)


def state_instruction(config, tokens, instruction):
    """e(l) broadcast to the frames' batch dims where the networks read App. B.4's state parts, else None."""
    if not config.method.inputs.state:
        return None
    return broadcast_instruction(instruction, tokens)
