"""Device mesh, placement and the collectives of data-parallel training (SPEC "Scale").

One mesh axis, ``DATA``, over the devices used. Data-parallel training has G groups (``TrainConfig.groups``, a
multiple of the number of devices); every array that belongs to a group carries a leading group axis sharded
as ``P(DATA)``: each device holds G / devices groups. Parameters and optimizer states are replicated (``P()``).

The experience bank is either replicated or, when it is large, sharded by rows (``bank_specs``): the per-row
arrays in equal contiguous blocks of whole rollout slots, the small per-rollout arrays whole on every device.
``choose_bank_placement`` picks: replicate while the bank takes at most ``TrainConfig.bank_replicate_fraction``
(default 1/4) of one device's memory, or when the rows cannot be split into whole slots, or on one device, or
when the device does not report its memory (CPU); else shard. A sharded bank is read through ``take_rows``
(row gathers) and ``efn_jax.retrieval.retrieval.retrieve_sharded`` (top-k per shard, merged).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA = "data"  # the mesh axis
# the per-row bank arrays
ROW_FIELDS = ("keys", "tokens", "actions", "executed", "rollout_id", "step_idx", "successor", "valid")
PLACEMENTS = ("auto", "replicated", "sharded")


def make_mesh(num_devices: int | None = None, devices=None) -> Mesh:
    """A 1-d mesh (axis ``DATA``) over the first ``num_devices`` of ``devices`` (default: all, ``jax.devices()``,
    every process's devices under ``jax.distributed``)."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"asked for {n} devices, {len(devices)} available")
    return Mesh(np.array(devices[:n]), (DATA,))


def device_name(device=None) -> str:
    """'gpu NVIDIA H100 80GB HBM3', or just 'cpu' where the kind repeats the platform (default: the first device)."""
    device = device or jax.devices()[0]
    kind = getattr(device, "device_kind", "")
    return device.platform if kind in ("", device.platform) else f"{device.platform} {kind}"


# ----------------------------------------------------------------------------------------------- placement
def bank_specs(bank, sharded: bool):
    """PartitionSpecs of a bank: everything replicated, or the per-row arrays split by rows."""
    specs = jax.tree.map(lambda _: P(), bank)
    if sharded:
        specs = specs.replace(**{name: P(DATA) for name in ROW_FIELDS})
    return specs


def tree_nbytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)
               if hasattr(x, "shape") and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key))


def device_memory(device) -> int | None:
    """Bytes the device may allocate, or None where it does not say (CPU)."""
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        return None
    return int(stats["bytes_limit"]) if stats and "bytes_limit" in stats else None


def choose_bank_placement(bank, mesh: Mesh, mode: str = "auto", replicate_fraction: float = 0.25) -> str:
    """"replicated" or "sharded" (see the module docstring for the ``auto`` rule)."""
    if mode not in PLACEMENTS:
        raise ValueError(f"unknown bank placement {mode!r}; use one of {PLACEMENTS}")
    n = mesh.devices.size
    if mode == "sharded" and bank.max_rollouts % n:
        raise ValueError(f"a sharded bank needs max_rollouts ({bank.max_rollouts}) divisible by the {n} devices")
    if mode != "auto":
        return mode
    return auto_placement(tree_nbytes(bank), n, bank.max_rollouts, device_memory(mesh.devices.flat[0]),
                          replicate_fraction)


def auto_placement(nbytes: int, devices: int, max_rollouts: int, device_bytes: int | None,
                   replicate_fraction: float = 0.25) -> str:
    """The ``auto`` rule: shard a bank of ``nbytes`` over ``devices`` only when it takes more than
    ``replicate_fraction`` of one device's memory, the device says how much it has, and the rows split into
    whole rollout slots; else replicate."""
    if devices == 1 or max_rollouts % devices or device_bytes is None:
        return "replicated"
    return "sharded" if nbytes > replicate_fraction * device_bytes else "replicated"


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def put(tree, specs, mesh: Mesh):
    """Place ``tree`` on ``mesh`` with ``specs`` (a prefix tree of PartitionSpecs). In one process this is
    ``jax.device_put``; under ``jax.distributed`` each process passes the same host values and keeps its part."""
    shardings = jax.tree.map(lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, P))
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def one(x, sharding):
        if _is_key(x):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(one(jax.random.key_data(x), sharding), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    flat, treedef = jax.tree.flatten(tree)
    return treedef.unflatten([one(x, s) for x, s in zip(flat, treedef.flatten_up_to(shardings))])


# ----------------------------------------------------------------------------------------------- collectives
def take_rows(shard, rows, axis_name: str = DATA):
    """``whole[rows]`` for a row-sharded ``whole`` of which this device holds ``shard`` (equal contiguous blocks
    along ``axis_name``; call inside ``shard_map``). Every device serves the requests for the rows it holds and
    the answers are summed back to their owners: one value plus zeros, so the result is exact."""
    rows = jnp.asarray(rows, jnp.int32)
    flat = rows.reshape(-1)
    n = shard.shape[0]
    wanted = jax.lax.all_gather(flat, axis_name, tiled=True) - jax.lax.axis_index(axis_name) * n
    here = (wanted >= 0) & (wanted < n)
    values = shard[jnp.clip(wanted, 0, n - 1)]
    values = jnp.where(here.reshape(here.shape + (1,) * (values.ndim - 1)), values, jnp.zeros((), shard.dtype))
    out = jax.lax.psum_scatter(values, axis_name, scatter_dimension=0, tiled=True)
    return out.reshape(rows.shape + shard.shape[1:])


def resolve_devices(devices: str | int = "auto", groups: int | None = None, distributed: bool = False):
    """(mesh size, data-parallel groups) for a run: ``devices`` "auto" takes every device (every process's under
    ``jax.distributed``), a count the first N; ``groups`` defaults to one per device and must be a multiple of
    them. Raises ``UsageError`` naming what does not fit."""
    from efn_jax.errors import UsageError

    available = jax.device_count()
    n = available if devices == "auto" else int(devices)
    if n > available:
        raise UsageError(f"--devices {n}: only {available} device(s) available")
    if distributed and n != available:
        raise UsageError(f"--distributed trains on all {available} devices of all processes; use --devices auto")
    groups = groups or n
    if groups % n:
        raise UsageError(f"--groups {groups} must be a multiple of the number of devices ({n})")
    return n, groups
