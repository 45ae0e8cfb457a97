"""Batched MJX tabletop manipulation suites (spatial / object / goal / long) and their frozen base policy.

    env = envs.make("spatial")                    # multi-task suite env (task drawn per episode)
    env = envs.make("all")                        # every task of every suite
    env = envs.make("long/red_cube_red_plate_then_green_box_tray", horizon=80)
    env = envs.make_batched("object", num_envs=256)   # VmapWrapper + fresh-key auto-reset
    policy = env.base_policy                      # tokens / instruction / latent_action / decode
    spec = envs.spec("spatial")                   # what efn_jax.running.experiment trains and evaluates on
    env = envs.make("object", sites=envs.TRAIN_SITES)   # deployment sites: a per-site camera shift (envs/sites.py)

Overrides accepted by `make`: horizon, num_tokens, token_dim, action_tokens, substeps,
encoder_seed, token_set, impl, num_worlds, sites (env; ``sites=(first, count)``: each episode draws a
deployment site from that range, `envs.sites`); action_dim, instruction_dim, controller (base policy, a
`ControllerConfig`). ``impl="warp"`` steps the physics with MJX's Warp backend (warp-lang, the [warp] extra);
`make_batched` sizes its shared contact budget from ``num_envs``.
"""
from __future__ import annotations

from envs import bc_policy, sites, tasks
from envs.base_policy import BasePolicy, ControllerConfig, PolicyShapes
from envs.catalog import ALL, BASES, ENV_VERSION, READS_VERSIONS, list_suites, list_tasks, make, make_batched
from envs.sites import HELD_OUT_SITES, HELD_OUT_SITES_2, TRAIN_SITES, view_shift
from envs.suite import spec
from envs.tabletop import TabletopEnv
from envs.wrappers import FreshAutoResetWrapper

__all__ = ["ENV_VERSION", "make", "make_batched", "spec", "list_suites", "list_tasks", "TabletopEnv", "BasePolicy",
           "ControllerConfig", "PolicyShapes", "FreshAutoResetWrapper", "READS_VERSIONS",
           "BASES", "ALL", "sites", "tasks", "bc_policy", "TRAIN_SITES", "HELD_OUT_SITES", "HELD_OUT_SITES_2",
           "view_shift"]
