"""Deployment sites: each site's camera is miscalibrated by a fixed xy shift the current frame cannot reveal.

A site is an int id. The camera of site ``s`` sees every object and region displaced by ``view_shift(s)`` in xy;
the gripper's own position (kinematics / proprioception) is exact. Both the frozen scene encoder (the tokens
``state.obs``) and the scripted base policy's perception look through this camera, so at a site the base policy
aligns the gripper with the *perceived* object and misses it by the shift. One frame cannot tell two sites apart
(every layout is drawn afresh), but a successful rollout of the same site can: at its grasp the relative token
"object - gripper" reads the shift.

    env = envs.make("object", sites=TRAIN_SITES)   # each episode draws its site from [0, 64)
    env.reset(key).info["site"], .info["view_shift"]

The shift's spread is chosen so that the base policy's success falls well below its fixed-scene success at every
suite and yet almost every training site keeps some successes (the calibration runs: envs/README.md "Deployment
sites"). The clip keeps a grasp that really is on the object within `envs.base_policy.NEAR_XY` of where the camera
sees it (3 cm: else the base would take a corrected grasp for a miss).

Named site ranges, ``(first, count)``, fixed now: the training sites, and held-out sites that no training run
may use (the test of generalisation to an unseen site's calibration).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

# Why these values: the base policy's success roughly halves over TRAIN_SITES, and nearly every site keeps successes
SITE_SHIFT_STD = 0.02  # m per axis: the camera miscalibration's spread over sites
SITE_SHIFT_MAX = 0.025  # m: the norm is clipped: no site hopeless for the base, and below base_policy.NEAR_XY
SITE_SEED = 20250611  # the fixed seed of every site's shift (a site's shift never changes)

TRAIN_SITES = (0, 64)  # (first, count): the sites training runs draw from
HELD_OUT_SITES = (1000, 16)  # (first, count): sites never used in training, for evaluation on unseen calibrations
# A second held-out range, fixed before any run evaluated the site demonstrations: results reported on
# HELD_OUT_SITES are confirmed on it, so that no choice made while looking at the first range carries over
HELD_OUT_SITES_2 = (2000, 16)


def view_shift(site) -> jax.Array:
    """The xy shift float32[2] (m) through which site ``site``'s camera sees objects and regions; deterministic per
    site, jittable on a traced int32 site: ``SITE_SHIFT_STD * N(0, I)`` from the site's key, its norm clipped to
    ``SITE_SHIFT_MAX``."""
    key = jax.random.fold_in(jax.random.key(SITE_SEED), jnp.asarray(site, jnp.int32))
    shift = SITE_SHIFT_STD * jax.random.normal(key, (2,), jnp.float32)
    norm = jnp.linalg.norm(shift)
    return (shift * jnp.minimum(1.0, SITE_SHIFT_MAX / jnp.maximum(norm, 1e-12))).astype(jnp.float32)


def site_range(sites: tuple[int, int]) -> tuple[int, int]:
    """Validates a ``(first, count)`` range and returns it as a tuple of ints (lists from JSON are accepted)."""
    try:
        first, count = (int(x) for x in sites)
    except (TypeError, ValueError):
        raise ValueError(f"sites must be (first, count), got {sites!r}") from None
    if count < 1 or first < 0:
        raise ValueError(f"sites must be (first >= 0, count >= 1), got {sites!r}")
    return first, count


def draw_site(rng: jax.Array, sites: tuple[int, int]) -> jax.Array:
    """A site id (int32) drawn uniformly from ``[first, first + count)``."""
    first, count = site_range(sites)
    return (first + jax.random.randint(rng, (), 0, count)).astype(jnp.int32)


def disjoint(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether two ``(first, count)`` site ranges share no site."""
    (fa, ca), (fb, cb) = site_range(a), site_range(b)
    return fa + ca <= fb or fb + cb <= fa
