"""BENCHMARK-ONLY SHIM: lets brax 0.14.2's SAC (``brax.training.agents.sac.train``) run on jax >= 0.10.

Used only by ``bench/train_throughput.py`` to run brax's SAC as a throughput peer; nothing in ``efn_jax`` or
``envs`` imports it. Call ``install()`` before importing ``brax.training.agents.sac``.

What it patches (only when missing, never overriding a real implementation):
  * ``jax.device_put_replicated`` -- removed in jax 0.10; brax's SAC ``_init_training_state`` (and
    ``brax.training.pmap.bcast_local_devices``) still call it to give the training state a leading device axis
    for ``jax.pmap``. The stand-in stacks each leaf ``len(devices)`` times and places the stack on those
    devices (one slice per device).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

PATCHED: list[str] = []


def _device_put_replicated(x, devices):
    """Stand-in for the removed ``jax.device_put_replicated``: leaves get a leading axis of len(devices)."""
    devices = list(devices)
    if len(devices) == 1:
        place = lambda a: jax.device_put(a, devices[0])
    else:
        mesh = jax.sharding.Mesh(np.asarray(devices), ("replica",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
        place = lambda a: jax.device_put(a, sharding)
    return jax.tree.map(lambda a: place(jnp.stack([jnp.asarray(a)] * len(devices))), x)


def install() -> list[str]:
    """Installs the stand-ins that this jax lacks; returns the names patched (also kept in ``PATCHED``)."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated
        PATCHED.append("jax.device_put_replicated")
    return list(PATCHED)
