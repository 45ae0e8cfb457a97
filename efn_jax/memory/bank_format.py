"""A saved experience bank's layout on disk and the checks ``bank_io.load`` runs on it: every file's presence, header,
size and JSON lines, every field's range and every count, each failure a ``BankFormatError`` naming the file."""
from __future__ import annotations

import json
import os
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax.memory.bank import RETENTIONS


class BankFormatError(ValueError):
    """A saved bank on disk is missing, truncated or inconsistent; the message names the file."""


# The layout:
#
#   meta.json        format, version, sizes, shapes, dtypes, vol, retention, cursor, counters, rng key data
#   steps.jsonl      one line per stored step: {"rollout_id", "step_idx", "task", "file", "row"}
#   keys.npy         [num_rows, C]        \
#   tokens.npy       [num_rows, L, C]      }  row-aligned: row r of each holds the step whose line says "row": r
#   actions.npy      [num_rows, T_a, D_a]  }  row-aligned: row r of each holds the step whose line says "row": r
#   executed.npy     [num_rows, T_a, D_a] /   ("file" names the feature file, tokens.npy)
#   rollouts.jsonl   one line per stored rollout: {"uid", "slot", "task", "site", "success", "length",
#                    "inserted", "instruction_row"}
#   instructions.npy [num_rollouts, D_l]
#   meta.json's "crc32" holds every other file's CRC-32, checked on load (banks saved before it was added load
#   without the check).
#
# Steps are written grouped by rollout in insertion order. Derived fields (valid, successor, rollout_valid)
# are rebuilt on load; empty rows and slots get the canonical empty values, so save -> load is exact.
# Version 1 (before deployment sites) had no executed.npy and no "site": it loads with executed = actions
# and site 0.

FORMAT = "efn_jax.bank"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
META_FILE, STEPS_FILE, ROLLOUTS_FILE = "meta.json", "steps.jsonl", "rollouts.jsonl"
ROW_FILES = {"keys": "keys.npy", "tokens": "tokens.npy", "actions": "actions.npy", "executed": "executed.npy"}
INSTRUCTIONS_FILE = "instructions.npy"
FEATURE_FILE = ROW_FILES["tokens"]
_STEP_FIELDS = ("rollout_id", "step_idx", "task", "row")
_ROLLOUT_FIELDS = ("uid", "slot", "task", "site", "length", "inserted", "instruction_row")
_ADDED_IN_V2 = ("executed", "site")  # row file / rollout field absent from version 1


CHUNK_BYTES = 1 << 26  # bytes per read of a file being checksummed, and per device<->host transfer


def since(names, version: int) -> tuple:
    """The row files or rollout fields of ``names`` that a bank of format ``version`` stores."""
    return tuple(n for n in names if version >= 2 or n not in _ADDED_IN_V2)


def storage_dtype(dtype: np.dtype) -> np.dtype:
    """``.npy`` cannot describe ml_dtypes (bfloat16, float8): store their bits as unsigned ints."""
    dtype = np.dtype(dtype)
    return np.dtype(f"<u{dtype.itemsize}") if dtype.kind == "V" else dtype


def _fail(file: str, what: str):
    raise BankFormatError(f"{file}: {what}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def read_meta(directory: str) -> dict:
    path = os.path.join(directory, META_FILE)
    if not os.path.isfile(path):
        _fail(META_FILE, f"missing in {directory!r} (not a saved bank, or an interrupted save)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        _fail(META_FILE, f"malformed JSON ({e})")
    if not isinstance(meta, dict):
        _fail(META_FILE, "is not a JSON object")
    if meta.get("format") != FORMAT:
        _fail(META_FILE, f"format is {meta.get('format')!r}, expected {FORMAT!r}")
    if not _is_int(meta.get("version")) or meta["version"] not in READ_VERSIONS:
        _fail(META_FILE, f"unsupported format version {meta.get('version')!r} (this code reads versions "
                         f"{', '.join(map(str, READ_VERSIONS))})")
    ints = ("capacity", "max_rollouts", "slot_len", "instruction_dim", "num_tasks", "cursor", "num_inserted",
            "num_rows", "num_rollouts")
    for key in ints:
        if not _is_int(meta.get(key)) or not 0 <= meta[key] < 2 ** 31:
            _fail(META_FILE, f"field {key!r} must be a non-negative int32, got {meta.get(key)!r}")
    _check_meta_consistency(meta)
    return meta


def _check_meta_consistency(meta: dict) -> None:
    def need(cond, what):
        if not cond:
            _fail(META_FILE, what)

    need(meta["max_rollouts"] > 0 and meta["capacity"] == meta["max_rollouts"] * meta["slot_len"],
         "capacity != max_rollouts * slot_len")
    need(meta.get("retention") in RETENTIONS, f"unknown retention {meta.get('retention')!r}")
    need(meta.get("vol") is None or (_is_int(meta["vol"]) and meta["vol"] >= 1), "vol must be null or >= 1")
    need(meta["num_tasks"] >= 1, "num_tasks must be >= 1")
    need(meta["cursor"] < meta["max_rollouts"], "cursor out of range")
    for key in ("token_shape", "action_shape"):
        shape = meta.get(key)
        need(isinstance(shape, list) and len(shape) == 2 and all(_is_int(d) and d > 0 for d in shape),
             f"{key} must be a list of two positive integers")
    seen = meta.get("task_seen")
    need(isinstance(seen, list) and len(seen) == meta["num_tasks"] and all(_is_int(x) and x >= 0 for x in seen),
         "task_seen must list num_tasks non-negative integers")
    rng, words = meta.get("rng"), int(np.prod(jax.random.PRNGKey(0).shape))
    need(isinstance(rng, list) and len(rng) == words and all(_is_int(x) and 0 <= x < 2 ** 32 for x in rng),
         f"rng must be a list of {words} uint32 key words")
    dtypes = meta.get("dtypes")
    floats = since(("keys", "actions", "executed", "instructions"), meta["version"])
    need(isinstance(dtypes, dict) and isinstance(dtypes.get("tokens"), str)
         and all(dtypes.get(k) == "float32" for k in floats),
         f"dtypes must name the tokens dtype; {', '.join(floats)} are float32")
    need(meta["num_rows"] <= meta["capacity"], "num_rows exceeds capacity")
    need(meta["num_rollouts"] <= meta["max_rollouts"], "num_rollouts exceeds max_rollouts")


def read_array(directory: str, file: str, shape: tuple, dtype_name: str) -> np.ndarray:
    """Memory-map a ``.npy`` after checking its header (shape, dtype) and its size against the header."""
    path = os.path.join(directory, file)
    if not os.path.isfile(path):
        _fail(file, "missing")
    try:
        dtype = np.dtype(jnp.dtype(dtype_name))
    except TypeError:
        _fail(META_FILE, f"unknown dtype {dtype_name!r} for {file}")
    store = storage_dtype(dtype)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read_header is None:
                raise ValueError(f"unsupported .npy version {version}")
            got_shape, fortran, got_dtype = read_header(f)
            offset = f.tell()
    except Exception as e:  # noqa: BLE001 - any header problem is a format error
        _fail(file, f"not a readable .npy file ({e})")
    if tuple(got_shape) != tuple(shape):
        _fail(file, f"shape {tuple(got_shape)} does not match {tuple(shape)} expected from {META_FILE}")
    if got_dtype != store or fortran:
        _fail(file, f"dtype {got_dtype}{' (Fortran order)' if fortran else ''} does not match {store} "
                    f"(stored for {dtype_name})")
    expected = offset + int(np.prod(shape)) * store.itemsize
    if os.path.getsize(path) != expected:
        _fail(file, f"size {os.path.getsize(path)} bytes, expected {expected} (truncated or padded)")
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    return np.load(path, mmap_mode="r").view(dtype)


def _read_jsonl(directory: str, file: str, int_fields, count: int, extra) -> dict:
    """Parse a JSONL file into int64 columns; ``extra(record, line_no)`` checks non-integer fields."""
    path = os.path.join(directory, file)
    if not os.path.isfile(path):
        _fail(file, "missing")
    with open(path, "rb") as f:
        data = f.read()
    if data and not data.endswith(b"\n"):
        last = data.count(b"\n") + 1
        _fail(file, f"line {last} is truncated (no final newline)")
    lines = data.split(b"\n")[:-1] if data else []
    if len(lines) != count:
        _fail(file, f"has {len(lines)} lines, {META_FILE} says {count}")
    columns = {k: np.zeros((count,), np.int64) for k in int_fields}
    for i, line in enumerate(lines):
        try:
            record = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            _fail(file, f"line {i + 1} is not valid JSON ({e})")
        if not isinstance(record, dict):
            _fail(file, f"line {i + 1} is not a JSON object")
        for k in int_fields:
            if not _is_int(record.get(k)) or abs(record[k]) >= 2 ** 62:
                _fail(file, f"line {i + 1}: field {k!r} must be an integer, got {record.get(k)!r}")
            columns[k][i] = record[k]
        extra(record, i + 1)
    return columns


def _check_range(file: str, name: str, values: np.ndarray, lo: int, hi: int) -> None:
    bad = np.flatnonzero((values < lo) | (values >= hi))
    if bad.size:
        i = int(bad[0])
        _fail(file, f"line {i + 1}: {name} {int(values[i])} out of range [{lo}, {hi})")


def _check_unique(file: str, name: str, values: np.ndarray) -> None:
    order = np.argsort(values, kind="stable")
    repeats = order[1:][values[order][1:] == values[order][:-1]]
    if repeats.size:
        _fail(file, f"line {int(repeats.min()) + 1} repeats the {name} of an earlier line")


def read_rollouts(directory: str, meta: dict) -> dict:
    success = np.zeros((meta["num_rollouts"],), bool)

    def extra(record, line):
        if not isinstance(record.get("success"), bool):
            _fail(ROLLOUTS_FILE, f"line {line}: field 'success' must be true/false, got {record.get('success')!r}")
        success[line - 1] = record["success"]

    fields = since(_ROLLOUT_FIELDS, meta["version"])
    cols = _read_jsonl(directory, ROLLOUTS_FILE, fields, meta["num_rollouts"], extra)
    cols["success"] = success
    cols.setdefault("site", np.zeros((meta["num_rollouts"],), np.int64))  # version 1: one fixed scene
    f, n = ROLLOUTS_FILE, meta["num_rollouts"]
    _check_range(f, "slot", cols["slot"], 0, meta["max_rollouts"])
    _check_range(f, "task", cols["task"], 0, meta["num_tasks"])
    _check_range(f, "site", cols["site"], -2 ** 31, 2 ** 31)
    _check_range(f, "length", cols["length"], 1, meta["slot_len"] + 1)
    _check_range(f, "uid", cols["uid"], 0, meta["num_inserted"])
    _check_range(f, "inserted", cols["inserted"], 0, meta["num_inserted"])
    _check_range(f, "instruction_row", cols["instruction_row"], 0, n)
    for name in ("slot", "uid", "inserted", "instruction_row"):
        _check_unique(f, name, cols[name])
    if int(cols["length"].sum()) != meta["num_rows"]:
        _fail(f, f"rollout lengths sum to {int(cols['length'].sum())}, {META_FILE} says {meta['num_rows']} steps")
    return cols


def read_steps(directory: str, meta: dict, rollouts: dict) -> dict:
    def extra(record, line):
        if record.get("file") != FEATURE_FILE:
            _fail(STEPS_FILE, f"line {line}: field 'file' is {record.get('file')!r}, expected {FEATURE_FILE!r}")

    cols = _read_jsonl(directory, STEPS_FILE, _STEP_FIELDS, meta["num_rows"], extra)
    f = STEPS_FILE
    cols["dest"] = np.zeros((0,), np.int64)
    if meta["num_rows"] == 0:  # then there are no rollouts either (lengths >= 1 sum to num_rows)
        return cols
    _check_range(f, "row", cols["row"], 0, meta["num_rows"])
    _check_unique(f, "row", cols["row"])
    order = np.argsort(rollouts["uid"])
    pos = np.clip(np.searchsorted(rollouts["uid"][order], cols["rollout_id"]), 0, len(order) - 1)
    index = order[pos]  # rollout of each step
    known = rollouts["uid"][index] == cols["rollout_id"]
    if not np.all(known):
        i = int(np.argmin(known))
        _fail(f, f"line {i + 1}: rollout_id {int(cols['rollout_id'][i])} is not in {ROLLOUTS_FILE}")
    bad = np.flatnonzero(rollouts["task"][index] != cols["task"])
    if bad.size:
        i = int(bad[0])
        _fail(f, f"line {i + 1}: task {int(cols['task'][i])} differs from its rollout's task in {ROLLOUTS_FILE}")
    bad = np.flatnonzero((cols["step_idx"] < 0) | (cols["step_idx"] >= rollouts["length"][index]))
    if bad.size:
        i = int(bad[0])
        _fail(f, f"line {i + 1}: step_idx {int(cols['step_idx'][i])} out of range for its rollout's length")
    _check_unique(f, "(rollout_id, step_idx)", cols["rollout_id"] * meta["slot_len"] + cols["step_idx"])
    cols["dest"] = rollouts["slot"][index] * meta["slot_len"] + cols["step_idx"]
    return cols


def crc32(path: str) -> int:
    """The CRC-32 of a file's bytes, read in chunks."""
    crc = 0
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK_BYTES):
            crc = zlib.crc32(chunk, crc)
    return crc


def check_crc32(directory: str, meta: dict) -> None:
    """Every file's bytes against the CRC-32 ``save`` recorded (banks saved before it recorded them pass)."""
    sums = meta.get("crc32")
    if sums is None:
        return
    if not isinstance(sums, dict):
        _fail(META_FILE, "field 'crc32' must map file names to checksums")
    for file, want in sums.items():
        path = os.path.join(directory, str(file))
        if os.path.isfile(path) and crc32(path) != want:
            _fail(str(file), "its bytes differ from the CRC-32 meta.json recorded (the file is damaged)")
