"""EFN (Sec. 3): the residual that reads the retrieved experience. Its inputs are ``efn_jax.act.context``'s, its
frozen policy is ``efn_jax.act`` (``controllers.efn``)."""
from __future__ import annotations

from efn_jax import controllers
from efn_jax.act import context
from efn_jax.learners.base import Learner


def frozen(policy, config, params, bank):
    """EFN frozen: argmax retrieval and the squashed-mean residual."""
    return controllers.efn(policy, config, params, bank)


LEARNER = Learner(name="efn", style="EFN", train_flag="(the default)", context=context, frozen=frozen)
