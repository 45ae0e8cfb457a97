"""EFN (Sec. 3): the residual that reads the retrieved experience. Its inputs are ``efn_jax.learning.act.context``'s,
its frozen policy is ``efn_jax.act`` (``controllers.efn``)."""
from __future__ import annotations

from efn_jax.config.learners import EFN
from efn_jax.learners.base import Learner
from efn_jax.learning import controllers
from efn_jax.learning.act import context


def frozen(policy, config, params, bank):
    """EFN frozen: argmax retrieval and the squashed-mean residual."""
    return controllers.efn(policy, config, params, bank)


LEARNER = Learner(EFN, context=context, frozen=frozen)
