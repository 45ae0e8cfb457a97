"""The learner interface: what one learner adds to the shared pieces of the pipeline.

Every learner trains in the same loop (``efn_jax.training.Trainer``: the frozen base policy, the env step, the replay
and SAC's losses in ``efn_jax.sac``) and is scored in the same compiled rollout (``efn_jax.evaluation``). What
differs is declared once, in its own module of this package:

* its inputs: ``context`` builds the networks' ``Context`` from the frame, a0, the retrieved row and the previous
  step (the flags in ``config.method.inputs`` say which parts the networks read);
* its export: ``frozen`` is the trained policy as a controller (``efn_jax.controllers``' protocol); ``branch`` its
  row of the evaluation rollout, with the ``prepare`` it runs before the episodes (GC-TTT's test-time training, its
  one loss beyond SAC's), ``export_args`` the arrays that row takes, ``export_bank`` the bank saved with the policy.

``efn_jax.learners`` maps each ``config.method.learner`` name to its ``Learner``.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

from efn_jax.act import broadcast_instruction


def _params(baseline) -> Any:
    return baseline.params


@dataclasses.dataclass(frozen=True)
class Learner:
    name: str  # config.method.learner
    style: str  # how a reader names its policy ("ResAct-style")
    train_flag: str  # the train.py flags that train it
    # (config, bank, tokens, latent_action, rows, prev_tokens=None, prev_action=None, take=None, instruction=None,
    #  memory=None, site=None) -> networks.Context
    context: Callable
    frozen: Callable  # (policy, config, params, bank) -> controller
    # (policy, config, args, bank) -> (controller, prepare or None); None: (frozen(policy, config, args, bank), None)
    branch: Callable | None = None
    export_args: Callable = _params  # evaluator.Baseline -> the arrays its branch takes as ``args``
    adapted_params: Callable | None = None  # args -> the actor whose output head each env adapts (GC-TTT)
    export_bank: Callable | None = None  # (config, spec, bank, params) -> the bank exported with its policy

    def evaluation_branch(self, policy, config, args, bank):
        """(controller, prepare or None) of this learner's row in the evaluation rollout."""
        if self.branch is None:
            return self.frozen(policy, config, args, bank), None
        return self.branch(policy, config, args, bank)


def state_instruction(config, tokens, instruction):
    """e(l) broadcast to the frames' batch dims where the networks read App. B.4's state parts, else None."""
    if not config.method.inputs.state:
        return None
    return broadcast_instruction(instruction, tokens)
