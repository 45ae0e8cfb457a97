"""Checkpoints: exact-resume training state (orbax) and the self-contained exported policy.

Training state. ``save_checkpoint`` / ``restore_checkpoint`` write and read any pytree (the learner's
``TrainingState``: actor, critics, target critics, optax states, log alpha, PRNG keys, step counters, and the
replay buffer if you include it) under ``directory/<step>`` with an orbax ``CheckpointManager`` keeping the
last ``keep`` steps. Typed PRNG keys are stored as their raw key data and re-wrapped with the target's key
implementation, so restoring into a freshly initialised state resumes bit-exactly (unlike brax's SAC
checkpoints, which keep only policy params: google/brax#655).

Exported policy (``export_policy`` / ``load_policy``), one directory:

    config.json        {"format": "efn_jax.policy", "format_version": 1, "config": efn_jax.config.to_dict,
                        "params": {"file", "shapes", "dtypes"}, "bank": "bank"}      (written last)
    actor_params.npz   the actor's Flax variables, flattened with "/" keys
    bank/              efn_jax.memory.bank_io.save layout (the paper's one-JSON-line-per-step form, App. B.1)

``load_policy`` checks every part against the config and raises ``CheckpointError`` naming the problem.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import zipfile
import zlib
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import traverse_util

from efn_jax import config as cfglib
from efn_jax import learners
from efn_jax.errors import UsageError
from efn_jax.learning.act import actor_variables, make_act_fn
from efn_jax.learning.networks import abstract_params
from efn_jax.memory import bank as banklib
from efn_jax.memory import bank_io
from efn_jax.running import atomic

POLICY_FORMAT = "efn_jax.policy"
POLICY_FORMAT_VERSION = 1
CONFIG_FILE, PARAMS_FILE, BANK_DIR = "config.json", "actor_params.npz", "bank"


# how to recover a damaged export: the run's last checkpoint holds everything it was exported from
REEXPORT = ("export it again from the run's last checkpoint: train.py --resume --run_dir <the run> with the run's "
            "flags (its config.json 'command')")


class CheckpointError(UsageError):
    """A checkpoint or exported policy is missing, partial, of another format version, or does not match."""


# ----------------------------------------------------------------------------------- training state (orbax)

def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _is_empty(x) -> bool:
    return hasattr(x, "shape") and math.prod(x.shape) == 0


def _keys_to_data(tree):
    """Typed PRNG keys -> their uint32 key data (orbax stores plain arrays). Zero-size arrays (mjx.Data has
    some) become None: orbax refuses to save them, and restore rebuilds them from the target."""
    def leaf(x):
        if _is_empty(x):
            return None
        return jax.random.key_data(x) if _is_key(x) else x
    return jax.tree.map(leaf, tree)


def _is_uncommitted(x) -> bool:
    return isinstance(x, jax.Array) and not x.committed


def _abstract_storage(target):
    """What ``_keys_to_data(target)`` would look like, as ``ShapeDtypeStruct`` leaves (nothing is allocated),
    with the target's shardings where it has them: a restore lands on the target's devices and layout (a
    checkpoint written by a run over N devices restores into the same groups on any number of devices).
    Where the target's leaf is uncommitted, the leaf is an empty NumPy array instead, only a template: orbax then
    restores that leaf into a new host array, and ``_data_to_keys`` makes one uncommitted device copy of it."""
    def leaf(x):
        if _is_empty(x):
            return None
        sharding = getattr(x, "sharding", None)
        if _is_key(x):
            data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(x.shape, x.dtype))
        else:
            data = jnp.asarray(x) if not hasattr(x, "shape") else x
        if _is_uncommitted(x):
            return np.empty(data.shape, data.dtype)  # never written (orbax returns its own array): no pages touched
        return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=sharding)
    return jax.tree.map(leaf, target)


def _data_to_keys(restored, target):
    """Re-wrap key data as typed keys with the implementation of the matching target leaf, placed as that leaf.

    orbax returns arrays committed to a device. Where the target's leaf is an uncommitted array (a jit output on
    one device, as ``train.py``'s fresh state), the restored leaf is made uncommitted too (from the host array
    orbax read it into): jit compiles separate programs for committed and uncommitted arguments, and a resumed
    run must run (and find in the persistent compilation cache) the program of the run it continues."""
    def leaf(ref, data):
        if ref is None:  # an absent part of the state (e.g. no growth record)
            return None
        if data is None:  # a zero-size leaf, not stored
            return jnp.zeros(ref.shape, ref.dtype)
        if _is_uncommitted(ref):
            data = jnp.asarray(data)
        if _is_key(ref):
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(jnp.zeros((), ref.dtype)))
        return data
    return jax.tree.map(leaf, target, restored, is_leaf=lambda x: x is None)


def _manager(directory, keep: int | None = None, create: bool = True) -> ocp.CheckpointManager:
    """An orbax manager over ``directory``; readers pass ``create=False`` (and never save through it)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
    return ocp.CheckpointManager(os.path.abspath(os.fspath(directory)), options=options,
                                 item_handlers=ocp.StandardCheckpointHandler())


def save_checkpoint(directory, step: int, state, *, keep: int = 3, replace: bool = False) -> None:
    """Write ``state`` (any pytree of arrays, typed keys allowed) as step ``step``; keeps the newest ``keep``.

    Blocks until the checkpoint is committed (orbax writes atomically: a crash leaves no partial step), then
    records its leaves' checksums (``CHECKSUMS_FILE``), which ``restore_checkpoint`` verifies. Saving a step that
    already exists raises ``CheckpointError``, unless ``replace`` (the step is deleted first: a run that saved part
    of an epoch under that epoch's step saves the whole epoch there).
    """
    storage = _keys_to_data(state)
    with _manager(directory, keep=keep) as manager:
        if replace and int(step) in manager.all_steps():
            manager.delete(int(step))
        try:
            manager.save(int(step), args=ocp.args.StandardSave(storage), force=True)
        except ocp.checkpoint_manager.StepAlreadyExistsError as e:
            raise CheckpointError(f"step {int(step)} already exists in {os.fspath(directory)!r}") from e
        manager.wait_until_finished()
        kept = set(manager.all_steps())
    sums = {k: v for k, v in _read_checksums(directory).items() if int(k) in kept}
    sums[str(int(step))] = tree_checksums(storage)
    atomic.write_json(os.path.join(os.fspath(directory), CHECKSUMS_FILE), {CHECKSUM_KIND: sums}, indent=None)


CHECKSUMS_FILE = "checksums.json"  # beside the steps: {CHECKSUM_KIND: {step: {leaf: checksum}}}
CHECKSUM_KIND = "crc32"  # what the record holds; a record of another kind checks nothing


def tree_checksums(tree) -> dict[str, int]:
    """{leaf path: CRC-32 of its bytes} of a pytree of arrays (``_leaf_specs``' names), read on the host (orbax
    copies every leaf there to write it anyway). Empty where this process does not hold whole arrays (several
    processes: each holds its shards), and nothing is then checked."""
    if jax.process_count() > 1:
        return {}
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    host = jax.device_get([x for _, x in flat])
    return {"/".join(_path_name(e) for e in path): zlib.crc32(np.ascontiguousarray(x).view(np.uint8).reshape(-1))
            for (path, _), x in zip(flat, host)}


def _read_checksums(directory) -> dict:
    path = os.path.join(os.fspath(directory), CHECKSUMS_FILE)
    try:
        with open(path) as f:
            record = json.load(f)
        sums = record.get(CHECKSUM_KIND) if isinstance(record, dict) else None
        return sums if isinstance(sums, dict) else {}
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, ValueError):
        return {}  # a damaged record checks nothing; the steps themselves are intact or fail to read


def latest_step(directory) -> int | None:
    """The newest committed step under ``directory``, or None (also when the directory does not exist)."""
    if not os.path.isdir(directory):
        return None
    with _manager(directory, create=False) as manager:
        return manager.latest_step()


def all_steps(directory) -> list[int]:
    """Committed steps under ``directory``, oldest first."""
    if not os.path.isdir(directory):
        return []
    with _manager(directory, create=False) as manager:
        return sorted(manager.all_steps())


def restore_checkpoint(directory, target_state, step: int | None = None):
    """Restore step ``step`` (default: the latest) into the structure, shapes and dtypes of ``target_state``
    (a concrete state, e.g. a fresh ``init_training_state``, or its ``jax.eval_shape``).

    The checkpoint's tree is compared with the target's leaf by leaf before anything is read; a missing,
    unexpected or differently shaped leaf raises ``CheckpointError`` naming it. A step whose files cannot be read,
    or whose leaves differ from the checksums recorded when it was saved, raises ``CheckpointError`` naming it and
    how to recover (the step before it).
    """
    steps = all_steps(directory)
    if not steps:
        raise CheckpointError(f"no checkpoint found in {os.fspath(directory)!r}")
    step = steps[-1] if step is None else int(step)
    if step not in steps:
        raise CheckpointError(f"no checkpoint for step {step} in {os.fspath(directory)!r} (have {steps})")
    abstract = _abstract_storage(target_state)
    with _manager(directory, create=False) as manager:
        try:
            saved = _leaf_specs(manager.item_metadata(step).tree)
        except Exception as e:  # noqa: BLE001 - orbax, tensorstore and JSON errors of damaged files
            raise _damaged(directory, step, steps, e) from None
        _check_compatible(saved, _leaf_specs(abstract), step)
        try:
            restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # noqa: BLE001
            raise _damaged(directory, step, steps, e) from None
    want = _read_checksums(directory).get(str(step))
    if want:
        got = tree_checksums(restored)
        bad = sorted(k for k in want if k in got and got[k] != want[k])
        if bad:
            raise _damaged(directory, step, steps, f"{len(bad)} arrays differ from their checksums, e.g. {bad[0]}")
    return _data_to_keys(restored, target_state)


def _damaged(directory, step: int, steps: list[int], why) -> CheckpointError:
    earlier = [s for s in steps if s < step]
    path = os.path.join(os.fspath(directory), str(step))
    why = why if isinstance(why, str) else (str(why).strip().splitlines() or [type(why).__name__])[0][:300]
    recover = (f"remove {path!r} to resume from step {earlier[-1]}" if earlier else
               "no earlier step is kept: start the run over")
    return CheckpointError(f"checkpoint step {step} in {os.fspath(directory)!r} is damaged ({why}); {recover}")


def _path_name(entry) -> str:
    for attr in ("name", "key", "idx"):  # GetAttrKey, DictKey, SequenceKey: orbax saves all as dict keys
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def _leaf_specs(tree) -> dict[str, tuple]:
    """``{'a/b/0': (shape, dtype)}`` for every array leaf, with dataclass / dict / sequence keys unified."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(_path_name(e) for e in path): (tuple(x.shape), jnp.dtype(x.dtype)) for path, x in flat}


def _check_compatible(saved: dict, wanted: dict, step: int) -> None:
    missing, extra = sorted(set(wanted) - set(saved)), sorted(set(saved) - set(wanted))
    if missing or extra:
        raise CheckpointError(f"checkpoint step {step} does not match the target state: leaves missing from the "
                              f"checkpoint {missing[:5]}, leaves the target lacks {extra[:5]}")
    for name, (shape, dtype) in wanted.items():
        if saved[name] != (shape, dtype):
            raise CheckpointError(f"checkpoint step {step} does not match the target state: {name} is "
                                  f"{saved[name][1]}{list(saved[name][0])}, the target has {dtype}{list(shape)}")


# ----------------------------------------------------------------------------------- exported policy

class LoadedPolicy(NamedTuple):
    """An exported policy: ``act(tokens, latent_action, instruction, rng, deterministic=True)`` is ``efn_jax.act``
    jitted and closed over ``params`` (actor variables), ``bank`` and ``config``."""

    config: cfglib.EFNConfig
    params: Any
    bank: banklib.ExperienceBank
    act: Callable


def _storage(x: np.ndarray) -> np.ndarray:
    """``.npz`` cannot describe ml_dtypes (bfloat16): store their bits as unsigned ints."""
    return x.view(f"<u{x.dtype.itemsize}") if x.dtype.kind == "V" else x


def _flat_params(params) -> dict[str, np.ndarray]:
    flat = traverse_util.flatten_dict(jax.device_get(actor_variables(params)), sep="/")
    return {k: np.asarray(v) for k, v in flat.items()}


def _write_policy(directory: str, flat: dict, config: cfglib.EFNConfig, bank) -> None:
    np.savez(os.path.join(directory, PARAMS_FILE), **{k: _storage(v) for k, v in flat.items()})
    bank_io.save(bank, os.path.join(directory, BANK_DIR))
    manifest = {
        "format": POLICY_FORMAT, "format_version": POLICY_FORMAT_VERSION, "config": cfglib.to_dict(config),
        "params": {"file": PARAMS_FILE, "shapes": {k: list(v.shape) for k, v in flat.items()},
                   "dtypes": {k: v.dtype.name for k, v in flat.items()}},
        "bank": BANK_DIR,
    }
    with open(os.path.join(directory, CONFIG_FILE), "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")


def export_policy(path, params, config: cfglib.EFNConfig, bank, *, overwrite: bool = False) -> str:
    """Write a self-contained policy directory (config + actor params + bank) atomically; returns its path.

    ``params``: actor variables or ``init_params``' ``{'actor', 'critic'}`` dict (only the actor is kept).
    The parameters and the bank are checked against ``config`` first, so a bad export fails here, not at load.
    """
    path = os.path.abspath(os.fspath(path))
    if os.path.lexists(path) and not overwrite:
        raise CheckpointError(f"{path!r} already exists (pass overwrite=True to replace it)")
    flat = _flat_params(params)
    _check_params(flat, config, where="export_policy")
    _check_bank(bank, config, where="export_policy")
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.tmp-", dir=parent)
    try:
        _write_policy(tmp, flat, config, bank)
        if os.path.lexists(path):
            shutil.rmtree(path)
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _read_manifest(path: str) -> dict:
    if not os.path.isdir(path):
        raise CheckpointError(f"no exported policy at {path!r} (not a directory)")
    file = os.path.join(path, CONFIG_FILE)
    if not os.path.isfile(file):
        raise CheckpointError(f"{path!r} is not a complete exported policy: {CONFIG_FILE} is missing")
    try:
        with open(file) as f:
            manifest = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{CONFIG_FILE} in {path!r} is not valid JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != POLICY_FORMAT:
        raise CheckpointError(f"{CONFIG_FILE} in {path!r} is not an efn_jax policy (format "
                              f"{manifest.get('format') if isinstance(manifest, dict) else None!r})")
    version = manifest.get("format_version")
    if version != POLICY_FORMAT_VERSION:
        raise CheckpointError(f"{CONFIG_FILE} in {path!r} has format version {version!r}; this code reads "
                              f"version {POLICY_FORMAT_VERSION}")
    return manifest


def _read_config(manifest: dict, path: str) -> cfglib.EFNConfig:
    try:
        return cfglib.from_dict(manifest["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{CONFIG_FILE} in {path!r}: the config cannot be read ({e})") from e


def _read_params(path: str, manifest: dict) -> dict[str, np.ndarray]:
    file = os.path.join(path, PARAMS_FILE)
    if not os.path.isfile(file):
        raise CheckpointError(f"{path!r} is not a complete exported policy: {PARAMS_FILE} is missing")
    dtypes = manifest.get("params", {}).get("dtypes", {})
    try:
        with np.load(file, allow_pickle=False) as data:
            flat = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        why = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"{file!r} is damaged ({why}); {REEXPORT}") from None
    return {k: v.view(jnp.dtype(dtypes[k])) if k in dtypes and v.dtype.name != dtypes[k] else v
            for k, v in flat.items()}


def _check_params(flat: dict, config: cfglib.EFNConfig, where: str) -> None:
    """Every actor parameter the config implies must be present with its exact shape and dtype."""
    shapes = abstract_params(config, learners.of(config).networks_memory(config))["actor"]
    want = {k: v for k, v in traverse_util.flatten_dict(shapes, sep="/").items()}
    missing, extra = sorted(set(want) - set(flat)), sorted(set(flat) - set(want))
    if missing or extra:
        raise CheckpointError(f"{where}: actor parameters do not match config {config.name!r}: missing "
                              f"{missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected "
                              f"{extra[:5]}{'...' if len(extra) > 5 else ''}")
    for k, spec in want.items():
        got = flat[k]
        if tuple(got.shape) != tuple(spec.shape) or got.dtype != spec.dtype:
            raise CheckpointError(f"{where}: actor parameter {k} is {got.dtype}{list(got.shape)}, config "
                                  f"{config.name!r} needs {spec.dtype}{list(spec.shape)}")


def _check_bank(bank, config: cfglib.EFNConfig, where: str) -> None:
    s = config.shapes
    for name, got, want in (("token shape", bank.token_shape, s.token_shape),
                            ("action shape", bank.action_shape, s.action_shape),
                            ("instruction dim", bank.instruction_dim, s.instruction_dim)):
        if tuple(np.atleast_1d(got)) != tuple(np.atleast_1d(want)):
            raise CheckpointError(f"{where}: bank {name} {got} does not match config {config.name!r} ({want})")


def _read_bank(path: str, manifest: dict):
    directory = os.path.join(path, manifest.get("bank", BANK_DIR))
    if not os.path.isdir(directory):
        raise CheckpointError(f"{path!r} is not a complete exported policy: the bank directory "
                              f"{os.path.basename(directory)}/ is missing")
    try:
        return bank_io.load(directory)
    except bank_io.BankFormatError as e:
        raise CheckpointError(f"the bank in {path!r} cannot be loaded: {e}; {REEXPORT}") from None


def load_policy(path) -> LoadedPolicy:
    """Load an ``export_policy`` directory; raises ``CheckpointError`` naming what is missing or mismatched."""
    path = os.path.abspath(os.fspath(path))
    manifest = _read_manifest(path)
    config = _read_config(manifest, path)
    flat = _read_params(path, manifest)
    _check_params(flat, config, where=f"load_policy({path!r})")
    bank = _read_bank(path, manifest)
    _check_bank(bank, config, where=f"load_policy({path!r})")
    params = traverse_util.unflatten_dict({k: jnp.asarray(v) for k, v in flat.items()}, sep="/")
    return LoadedPolicy(config=config, params=params, bank=bank, act=make_act_fn(params, bank, config))
