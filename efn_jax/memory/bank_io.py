"""The experience bank's disk format (host side, NumPy): ``save`` and ``load`` write and read the paper's layout,
one JSON line per stored step plus row-aligned array files (App. B.1), atomically (a bank interrupted mid-save
leaves the previous one in place), and ``load`` refuses a missing, truncated or inconsistent directory with a
``BankFormatError`` naming the file. The layout and those checks live in ``efn_jax.memory.bank_format``, the
device structure itself in ``efn_jax.memory.bank``.

    bank_io.save(bank, "runs/banks/spatial")
    bank = bank_io.load("runs/banks/spatial")
"""
from __future__ import annotations

import functools
import json
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax.memory.bank import ExperienceBank, stored_rollouts
from efn_jax.memory.bank_format import (CHUNK_BYTES, FEATURE_FILE, FORMAT, FORMAT_VERSION, INSTRUCTIONS_FILE,
                                        META_FILE, READ_VERSIONS, ROLLOUTS_FILE, ROW_FILES, STEPS_FILE,
                                        BankFormatError, check_crc32, crc32, read_array, read_meta, read_rollouts,
                                        read_steps, since, storage_dtype)

__all__ = ["BankFormatError", "FORMAT", "FORMAT_VERSION", "READ_VERSIONS", "META_FILE", "save", "load",
           "remove_temporaries"]


def _chunk_rows(array) -> int:
    """Rows moved per device<->host transfer: about 64 MB, at most the whole array (one shape per bank)."""
    row_bytes = max(1, int(np.prod(array.shape[1:])) * array.dtype.itemsize)
    return max(1, min(array.shape[0], CHUNK_BYTES // row_bytes))


@jax.jit
def _gather_rows(array, rows):
    return jnp.take(array, rows, axis=0, mode="clip")


@functools.partial(jax.jit, donate_argnums=0)
def _scatter_rows(array, rows, values):
    return array.at[rows].set(values, mode="drop")  # rows >= len(array) (padding) are dropped


def _padded(index: np.ndarray, size: int, fill: int) -> np.ndarray:
    return np.concatenate([index, np.full(size - len(index), fill, index.dtype)]).astype(np.int32)


def _write_rows(path: str, array, rows: np.ndarray) -> None:
    """Write ``array[rows]`` to a ``.npy`` chunk by chunk (no full host copy of a device bank)."""
    store = storage_dtype(array.dtype)
    out = np.lib.format.open_memmap(path, mode="w+", dtype=store, shape=(len(rows),) + tuple(array.shape[1:]))
    step = _chunk_rows(array)
    for i in range(0, len(rows), step):
        index = rows[i:i + step]
        values = np.asarray(_gather_rows(array, _padded(index, step, 0)))[:len(index)]
        out[i:i + len(index)] = values.view(store)
    out.flush()
    del out


def _write_jsonl(path: str, records) -> None:
    with open(path, "w") as f:
        for record in records:
            f.write(json.dumps(record, separators=(",", ":")) + "\n")


def _stored_layout(bank: ExperienceBank):
    """(slots in insertion order, their lengths, rows grouped by rollout) of the stored rollouts."""
    slots, lengths = stored_rollouts(bank)
    rows = [s * bank.slot_len + np.arange(n) for s, n in zip(slots, lengths)]
    rows = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0,), np.int64)
    return slots, lengths, rows


def _meta(bank: ExperienceBank, n_rows: int, n_rollouts: int) -> dict:
    return {
        "format": FORMAT, "version": FORMAT_VERSION,
        "capacity": bank.capacity, "max_rollouts": bank.max_rollouts, "slot_len": bank.slot_len,
        "token_shape": list(bank.token_shape), "action_shape": list(bank.action_shape),
        "instruction_dim": bank.instruction_dim,
        "dtypes": {"keys": str(bank.keys.dtype), "tokens": str(bank.tokens.dtype),
                   "actions": str(bank.actions.dtype), "executed": str(bank.executed.dtype),
                   "instructions": str(bank.rollout_instruction.dtype)},
        "vol": bank.vol, "retention": bank.retention, "num_tasks": bank.num_tasks,
        "cursor": int(bank.cursor), "num_inserted": int(bank.num_inserted),
        "task_seen": [int(x) for x in np.asarray(bank.task_seen)],
        "rng": [int(x) for x in np.asarray(bank.rng).reshape(-1)],
        "num_rows": n_rows, "num_rollouts": n_rollouts,
        "files": {**ROW_FILES, "steps": STEPS_FILE, "rollouts": ROLLOUTS_FILE, "instructions": INSTRUCTIONS_FILE},
    }


def _replace_dir(tmp: str, directory: str) -> None:
    """Move the finished ``tmp`` onto ``directory``; an existing bank is swapped out, then removed."""
    old = None
    if os.path.lexists(directory):
        old = tempfile.mkdtemp(prefix=f".{os.path.basename(directory)}.old-", dir=os.path.dirname(directory))
        os.rmdir(old)
        os.rename(directory, old)
    try:
        os.rename(tmp, directory)
    except BaseException:
        if old is not None:
            os.rename(old, directory)
        raise
    if old is not None and os.path.isdir(old) and not os.path.islink(old):
        shutil.rmtree(old, ignore_errors=True)
    elif old is not None:
        os.remove(old)


def _write_files(bank: ExperienceBank, out: str) -> None:
    """All files of the layout above into the directory ``out``, ``meta.json`` last."""
    slots, lengths, rows = _stored_layout(bank)
    for name, file in ROW_FILES.items():
        _write_rows(os.path.join(out, file), getattr(bank, name), rows)
    _write_rows(os.path.join(out, INSTRUCTIONS_FILE), bank.rollout_instruction, slots)
    per_slot = {k: np.asarray(getattr(bank, "rollout_" + k))[slots]
                for k in ("uid", "task", "site", "success", "inserted")}
    _write_jsonl(os.path.join(out, ROLLOUTS_FILE), (
        {"uid": int(per_slot["uid"][i]), "slot": int(slots[i]), "task": int(per_slot["task"][i]),
         "site": int(per_slot["site"][i]), "success": bool(per_slot["success"][i]), "length": int(lengths[i]),
         "inserted": int(per_slot["inserted"][i]), "instruction_row": i} for i in range(len(slots))))
    step_uid, step_task = np.repeat(per_slot["uid"], lengths), np.repeat(per_slot["task"], lengths)
    step_idx = rows - np.repeat(slots * bank.slot_len, lengths)
    _write_jsonl(os.path.join(out, STEPS_FILE), (
        {"rollout_id": int(step_uid[i]), "step_idx": int(step_idx[i]), "task": int(step_task[i]),
         "file": FEATURE_FILE, "row": i} for i in range(len(rows))))
    meta = _meta(bank, len(rows), len(slots))
    meta["crc32"] = {file: crc32(os.path.join(out, file)) for file in meta["files"].values()}
    with open(os.path.join(out, META_FILE), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")


def save(bank: ExperienceBank, directory, extra: dict | None = None) -> None:
    """Write the bank to ``directory`` in the paper's layout (App. B.1), atomically: everything is written to
    a temporary sibling directory, then renamed into place (an interrupted save leaves the old bank). ``extra``:
    {file name: JSON object} written beside the bank's files, in the same rename (e.g. its origin)."""
    directory = os.path.abspath(os.fspath(directory))
    parent = os.path.dirname(directory)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=_temporary_prefix(directory), dir=parent)
    try:
        _write_files(bank, tmp)
        for name, obj in (extra or {}).items():
            if name in ROW_FILES.values() or name in (META_FILE, STEPS_FILE, ROLLOUTS_FILE, INSTRUCTIONS_FILE):
                raise ValueError(f"save: extra file {name!r} would replace a file of the bank")
            with open(os.path.join(tmp, name), "w") as f:
                json.dump(obj, f, indent=1, sort_keys=True)
        _replace_dir(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _temporary_prefix(directory: str) -> str:
    return f".{os.path.basename(directory)}.tmp-"


def remove_temporaries(directory) -> None:
    """Removes the temporary copies ``save`` writes beside ``directory`` (what a save ended by a signal or a crash
    leaves); the bank itself is untouched."""
    directory = os.path.abspath(os.fspath(directory))
    parent, prefix = os.path.dirname(directory), _temporary_prefix(directory)
    if os.path.isdir(parent):
        for name in os.listdir(parent):
            if name.startswith(prefix):
                shutil.rmtree(os.path.join(parent, name), ignore_errors=True)


# --- load: validation helpers ------------------------------------------------------------------------------


def _device_rows(capacity: int, dest: np.ndarray, source: np.ndarray, src_rows: np.ndarray) -> jax.Array:
    """A zero ``[capacity, ...]`` device array with ``source[src_rows]`` scattered to rows ``dest``, filled
    chunk by chunk in place (host memory: one chunk; the file is memory-mapped)."""
    full = jnp.zeros((capacity,) + source.shape[1:], source.dtype)
    step = _chunk_rows(full)
    for i in range(0, len(dest), step):
        values = np.zeros((step,) + source.shape[1:], source.dtype)
        values[:len(dest[i:i + step])] = source[src_rows[i:i + step]]
        full = _scatter_rows(full, _padded(dest[i:i + step], step, capacity), values)
    return full


def load(directory) -> ExperienceBank:
    """Read a bank written by ``save``. Every file is validated (presence, shapes, dtypes, sizes, JSON lines,
    ranges, counts); any problem raises ``BankFormatError`` naming the file, never a partial bank."""
    directory = os.fspath(directory)
    meta = read_meta(directory)
    n_rows, n_roll, d = meta["num_rows"], meta["num_rollouts"], meta["dtypes"]
    token_shape, action_shape = tuple(meta["token_shape"]), tuple(meta["action_shape"])
    row_shapes = {"keys": (token_shape[1],), "tokens": token_shape, "actions": action_shape,
                  "executed": action_shape}
    arrays = {name: read_array(directory, ROW_FILES[name], (n_rows,) + row_shapes[name], d[name])
              for name in since(ROW_FILES, meta["version"])}
    arrays.setdefault("executed", arrays["actions"])  # version 1: executed = actions
    instructions = read_array(directory, INSTRUCTIONS_FILE, (n_roll, meta["instruction_dim"]), d["instructions"])
    rollouts = read_rollouts(directory, meta)
    steps = read_steps(directory, meta, rollouts)
    check_crc32(directory, meta)  # after the checks that name what is wrong; this one catches the rest
    return _assemble(meta, arrays, instructions, rollouts, steps)


def _row_columns(meta: dict, rollouts: dict, steps: dict) -> dict:
    """Per-row ids, step indices, successors (Sec. 3.2: step t+1 of the same rollout, -1 at the end), valid."""
    n, dest = meta["capacity"], steps["dest"]
    length_of_slot = np.zeros(meta["max_rollouts"], np.int64)
    length_of_slot[rollouts["slot"]] = rollouts["length"]
    cols = {"rollout_id": np.full(n, -1, np.int32), "step_idx": np.full(n, -1, np.int32),
            "successor": np.full(n, -1, np.int32), "valid": np.zeros(n, bool)}
    cols["rollout_id"][dest] = steps["rollout_id"]
    cols["step_idx"][dest] = steps["step_idx"]
    has_next = steps["step_idx"] + 1 < length_of_slot[dest // meta["slot_len"]]
    cols["successor"][dest] = np.where(has_next, dest + 1, -1)
    cols["valid"][dest] = True
    return cols


def _slot_columns(meta: dict, instructions: np.ndarray, rollouts: dict) -> dict:
    """Per-slot rollout metadata; empty slots get the canonical empty values of ``create``."""
    r, slots = meta["max_rollouts"], rollouts["slot"]
    cols = {"rollout_instruction": np.zeros((r,) + instructions.shape[1:], instructions.dtype),
            "rollout_length": np.zeros(r, np.int32), "rollout_success": np.zeros(r, bool),
            "rollout_task": np.full(r, -1, np.int32), "rollout_site": np.full(r, -1, np.int32),
            "rollout_valid": np.zeros(r, bool),
            "rollout_uid": np.full(r, -1, np.int32), "rollout_inserted": np.full(r, -1, np.int32)}
    cols["rollout_instruction"][slots] = instructions[rollouts["instruction_row"]]
    for name in ("length", "success", "task", "site", "uid", "inserted"):
        cols["rollout_" + name][slots] = rollouts[name]
    cols["rollout_valid"][slots] = True
    return cols


def _assemble(meta, arrays, instructions, rollouts, steps) -> ExperienceBank:
    """Build the full-capacity bank from validated columns."""
    features = {name: _device_rows(meta["capacity"], steps["dest"], source, steps["row"])
                for name, source in arrays.items()}
    columns = {**_row_columns(meta, rollouts, steps), **_slot_columns(meta, instructions, rollouts)}
    return ExperienceBank(
        **features, **{k: jnp.asarray(v) for k, v in columns.items()},
        task_seen=jnp.asarray(np.asarray(meta["task_seen"], np.int32)),
        cursor=jnp.asarray(meta["cursor"], jnp.int32),
        num_inserted=jnp.asarray(meta["num_inserted"], jnp.int32),
        rng=jnp.asarray(np.asarray(meta["rng"], np.uint32)),
        slot_len=meta["slot_len"], vol=meta["vol"], retention=meta["retention"], num_tasks=meta["num_tasks"],
    )
