"""Experience bank (efn_jax.memory.bank): append/successor invariants, volume cap and retention against a pure-Python
reference model, reservoir statistics, batched append, save/load round trip and corruption handling.

Shapes are constant across tests so that the module-scoped jitted functions compile once per bank config.
"""
from __future__ import annotations

import json
import os
import shutil
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax.memory import bank as B
from efn_jax.memory import bank_io as BIO

R, SLOT, L, C, TA, DA, DL, TASKS = 8, 6, 3, 5, 2, 3, 4, 3
CAP = R * SLOT
T = SLOT  # padded rollout length used everywhere (T < SLOT is tested once)

ROW_FIELDS = ("keys", "tokens", "actions", "rollout_id", "step_idx", "successor", "valid")
SLOT_FIELDS = ("rollout_instruction", "rollout_length", "rollout_success", "rollout_task", "rollout_valid",
               "rollout_uid", "rollout_inserted")
ALL_FIELDS = ROW_FIELDS + SLOT_FIELDS + ("task_seen", "cursor", "num_inserted", "rng")


# ---------------------------------------------------------------------------------------------------------
# helpers and shared jitted functions
# ---------------------------------------------------------------------------------------------------------


def new_bank(vol=None, retention="shortest_success", seed=0, **kw):
    return B.create(CAP, (L, C), (TA, DA), DL, R, num_tasks=TASKS, vol=vol, retention=retention, seed=seed, **kw)


def rollout(rng, t=T):
    return (rng.normal(size=(t, L, C)).astype(np.float32), rng.normal(size=(t, TA, DA)).astype(np.float32),
            rng.normal(size=(DL,)).astype(np.float32))


def ref_key(features, eps=1e-6):
    """Float64 NumPy Eq. 1-2."""
    def norm(x):
        return x / (np.linalg.norm(x, axis=-1, keepdims=True) + eps)
    tok = norm(np.asarray(features, np.float64))
    return norm(0.5 * norm(tok.mean(-2)) + 0.5 * norm(tok.max(-2)))


def host(bank):
    return {k: np.asarray(getattr(bank, k)) for k in ALL_FIELDS}


def assert_banks_equal(a, b):
    ha, hb = host(a), host(b)
    for k in ALL_FIELDS:
        assert ha[k].dtype == hb[k].dtype and ha[k].shape == hb[k].shape, k
        np.testing.assert_array_equal(ha[k], hb[k], err_msg=k)
    assert (a.slot_len, a.vol, a.retention, a.num_tasks) == (b.slot_len, b.vol, b.retention, b.num_tasks)


def fill(append_info, bank, rng, n, tasks=TASKS, lengths=(0, T + 1)):
    """Offer n random rollouts; returns (bank, offers) where offers record the inputs."""
    offers = []
    for _ in range(n):
        tok, act, ins = rollout(rng)
        succ, task, length = bool(rng.integers(2)), int(rng.integers(tasks)), int(rng.integers(*lengths))
        bank, admitted, slot = append_info(bank, tok, act, ins, succ, task, length)
        offers.append(dict(tok=tok, act=act, ins=ins, success=succ, task=task, length=length,
                           admitted=bool(admitted), slot=int(slot)))
    return bank, offers


# ---------------------------------------------------------------------------------------------------------
# pure-Python reference model of the retention rules
# ---------------------------------------------------------------------------------------------------------


class RefBank:
    """Slots of dicts; the rules of the bank's docstring written out in plain Python."""

    def __init__(self, vol, retention):
        self.vol, self.retention = vol, retention
        self.slots = [None] * R
        self.cursor, self.num_inserted, self.seen = 0, 0, [0] * TASKS
        self.paths = {"free": 0, "cap": 0, "global": 0}  # which rule decided each offer

    def offer(self, o):
        """Returns the expected (admitted, slot); for reservoir the random outcome is taken from ``o`` after
        checking that it is a legal one."""
        if o["length"] == 0:
            return False, -1
        self.seen[o["task"]] += 1
        stored = [s for s in range(R) if self.slots[s] is not None]
        same = [s for s in stored if self.slots[s]["task"] == o["task"]]
        at_cap = self.vol is not None and len(same) >= self.vol
        free = [s for s in range(R) if self.slots[s] is None]
        self.paths["cap" if at_cap else "free" if free else "global"] += 1
        if not at_cap and free:
            slot = min(free, key=lambda s: (s - self.cursor) % R)
            self.cursor = (slot + 1) % R
            return self._store(slot, o)
        pool = same if at_cap else stored
        if self.retention == "fifo":
            return self._store(min(pool, key=lambda s: self.slots[s]["inserted"]), o)
        if self.retention == "shortest_success":
            victim = max(pool, key=lambda s: (not self.slots[s]["success"], self.slots[s]["length"],
                                              -self.slots[s]["inserted"]))
            v = self.slots[victim]
            better = o["success"] and not v["success"]
            if better or (o["success"] == v["success"] and o["length"] <= v["length"]):
                return self._store(victim, o)
            return False, -1
        # reservoir: any pool member may be the victim; admission is random.
        if o["admitted"]:
            assert o["slot"] in pool, (o["slot"], pool)
            return self._store(o["slot"], o)
        return False, -1

    def _store(self, slot, o):
        self.slots[slot] = dict(uid=self.num_inserted, inserted=self.num_inserted, **{
            k: o[k] for k in ("task", "success", "length", "tok", "act", "ins")})
        self.num_inserted += 1
        return True, slot


def check_against_reference(bank, ref):
    h = host(bank)
    assert int(h["cursor"]) == ref.cursor and int(h["num_inserted"]) == ref.num_inserted
    np.testing.assert_array_equal(h["task_seen"], ref.seen)
    counts = np.zeros(TASKS, np.int32)
    for s in range(R):
        r = ref.slots[s]
        assert h["rollout_valid"][s] == (r is not None), s
        if r is None:
            continue
        counts[r["task"]] += 1
        assert (h["rollout_uid"][s], h["rollout_task"][s], h["rollout_success"][s], h["rollout_length"][s]) == \
               (r["uid"], r["task"], r["success"], r["length"]), s
    np.testing.assert_array_equal(np.asarray(B.task_counts(bank)), counts)
    if ref.vol is not None:
        assert counts.max() <= ref.vol


def check_rows(bank, ref):
    """Row-level invariants: stored features equal the inputs, keys equal the float64 reference, successor
    rows point to step + 1 of the same rollout, last steps and empty rows are -1 / zero."""
    h = host(bank)
    for s in range(R):
        r = ref.slots[s]
        rows = s * SLOT + np.arange(SLOT)
        n = 0 if r is None else r["length"]
        live, dead = rows[:n], rows[n:]
        assert h["valid"][live].all() and not h["valid"][dead].any()
        assert (h["rollout_id"][dead] == -1).all() and (h["successor"][dead] == -1).all()
        assert (h["step_idx"][dead] == -1).all()
        assert not h["tokens"][dead].any() and not h["keys"][dead].any() and not h["actions"][dead].any()
        if r is None:
            assert not h["rollout_instruction"][s].any()
            continue
        np.testing.assert_array_equal(h["tokens"][live], r["tok"][:n])
        np.testing.assert_array_equal(h["actions"][live], r["act"][:n])
        np.testing.assert_array_equal(h["rollout_instruction"][s], r["ins"])
        np.testing.assert_allclose(h["keys"][live], ref_key(r["tok"][:n]), atol=2e-6)
        np.testing.assert_allclose(np.linalg.norm(h["keys"][live], axis=-1), 1.0, atol=1e-5)
        assert (h["rollout_id"][live] == r["uid"]).all()
        np.testing.assert_array_equal(h["step_idx"][live], np.arange(n))
        succ = h["successor"][live]
        assert succ[-1] == -1
        np.testing.assert_array_equal(succ[:-1], live[1:])
        np.testing.assert_array_equal(h["rollout_id"][succ[:-1]], r["uid"])
        np.testing.assert_array_equal(h["step_idx"][succ[:-1]], np.arange(1, n))
    np.testing.assert_array_equal(np.asarray(B.successor_of(bank, np.arange(CAP))), h["successor"])


# ---------------------------------------------------------------------------------------------------------
# creation
# ---------------------------------------------------------------------------------------------------------


def test_create_empty_layout():
    bank = new_bank()
    h = host(bank)
    assert bank.capacity == CAP and bank.max_rollouts == R and bank.slot_len == SLOT
    assert bank.token_shape == (L, C) and bank.action_shape == (TA, DA) and bank.instruction_dim == DL
    assert (h["rollout_id"] == -1).all() and (h["successor"] == -1).all() and not h["valid"].any()
    assert not h["rollout_valid"].any() and int(B.num_rows(bank)) == 0 and int(B.num_rollouts(bank)) == 0
    np.testing.assert_array_equal(np.asarray(B.task_counts(bank)), np.zeros(TASKS))
    np.testing.assert_array_equal(np.asarray(bank.row_slot(jnp.arange(CAP))), np.arange(CAP) // SLOT)
    with pytest.raises(ValueError, match="multiple"):
        B.create(CAP + 1, (L, C), (TA, DA), DL, R)
    with pytest.raises(ValueError, match="retention"):
        new_bank(retention="lifo")
    with pytest.raises(ValueError, match="vol"):
        new_bank(vol=0)


def test_million_row_bank_fits():
    from efn_jax.config import Shapes

    s = Shapes()  # 1M rows with the default shapes: abstract evaluation only (4.6 GB need not fit this CPU)
    shapes = jax.eval_shape(lambda: B.create(1_000_000, s.token_shape, s.action_shape, s.instruction_dim, 4_000))
    assert shapes.tokens.shape == (1_000_000, 16, 64) and shapes.actions.shape == (1_000_000, 4, 16)
    total = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes))
    assert total < 4.95e9  # tokens 4.1 GB + keys/actions/executed 0.8 GB + small per-row/per-slot arrays, no copies


# ---------------------------------------------------------------------------------------------------------
# append and successor
# ---------------------------------------------------------------------------------------------------------


def test_append_successor_and_keys(append_info):
    rng = np.random.default_rng(1)
    bank, ref = new_bank(), RefBank(None, "shortest_success")
    short = jax.jit(B.append_rollout_info)  # T = 4 < slot_len: padding path
    for length in (4, 1, 3):
        tok, act, ins = rollout(rng, t=4)
        o = dict(tok=tok, act=act, ins=ins, success=True, task=1, length=length)
        bank, admitted, slot = short(bank, tok, act, ins, True, 1, length)
        o.update(admitted=bool(admitted), slot=int(slot))
        assert ref.offer(o) == (True, int(slot))
    bank, offers = fill(append_info, bank, rng, 3, lengths=(1, T + 1))
    for o in offers:
        assert ref.offer(o) == (o["admitted"], o["slot"])
    check_against_reference(bank, ref)
    check_rows(bank, ref)
    assert int(B.num_rows(bank)) == sum(r["length"] for r in ref.slots if r)
    assert int(B.num_rollouts(bank)) == 6
    # successor_of: -1 for row -1, out-of-range rows and invalid rows; works on any shape and under vmap.
    rows = np.array([[-1, CAP, CAP + 7], [0, 1, 3]])
    got = np.asarray(jax.jit(B.successor_of)(bank, rows))
    expected = [[-1, -1, -1], [1, 2, 3 + 1 if ref.slots[0]["length"] > 4 else -1]]
    np.testing.assert_array_equal(got, expected)
    vm = jax.vmap(B.successor_of, in_axes=(None, 0))(bank, jnp.arange(CAP).reshape(R, SLOT))
    np.testing.assert_array_equal(np.asarray(vm).reshape(-1), np.asarray(bank.successor))


def test_rollout_longer_than_slot_raises():
    rng = np.random.default_rng(2)
    tok, act, ins = rollout(rng, t=SLOT + 1)
    with pytest.raises(ValueError, match="does not fit"):
        B.append_rollout(new_bank(), tok, act, ins, True, 0)
    with pytest.raises(ValueError, match="does not fit"):
        jax.jit(B.append_rollout)(new_bank(), tok, act, ins, True, 0)


def test_length_zero_and_negative_append_nothing(append_info):
    rng = np.random.default_rng(3)
    bank, _ = fill(append_info, new_bank(vol=3, retention="reservoir"), rng, 4, lengths=(1, T + 1))
    for length in (0, -3):
        tok, act, ins = rollout(rng)
        after, admitted, slot = append_info(bank, tok, act, ins, True, 0, length)
        assert not bool(admitted) and int(slot) == -1
        assert_banks_equal(after, bank)


def test_length_is_clipped_to_T(append_info):
    rng = np.random.default_rng(4)
    tok, act, ins = rollout(rng)
    bank, admitted, slot = append_info(new_bank(), tok, act, ins, True, 0, T + 5)
    assert bool(admitted) and int(bank.rollout_length[slot]) == T


# ---------------------------------------------------------------------------------------------------------
# volume cap and retention against the reference model
# ---------------------------------------------------------------------------------------------------------

RETENTION_CASES = [
    ("shortest_success", 3), ("fifo", 3), ("reservoir", 3),  # per-task cap and global (3 * 3 tasks > 8 slots)
    ("shortest_success", None), ("fifo", None), ("reservoir", None),  # no cap: global eviction only
]


@pytest.mark.parametrize("retention,vol", RETENTION_CASES)
def test_retention_matches_reference(append_info, retention, vol):
    rng = np.random.default_rng(zlib.crc32(f"{retention}-{vol}".encode()))
    bank, ref = new_bank(vol=vol, retention=retention, seed=5), RefBank(vol, retention)
    results = []
    for _ in range(5):
        bank, offers = fill(append_info, bank, rng, 12)
        for o in offers:
            expected = ref.offer(o)
            assert (o["admitted"], o["slot"]) == expected, (o["task"], o["success"], o["length"])
            results.append(expected[0])
        check_against_reference(bank, ref)
    check_rows(bank, ref)
    assert any(results) and (retention == "fifo" or not all(results))
    assert ref.paths["global"] > 0 and (vol is None or ref.paths["cap"] > 0), ref.paths


def test_shortest_success_keeps_best(append_info):
    """At the cap the bank keeps the shortest successful rollouts (App. B.4)."""
    rng = np.random.default_rng(6)
    bank = new_bank(vol=3)
    history = []
    for _ in range(30):
        tok, act, ins = rollout(rng)
        succ, length = bool(rng.random() < 0.6), int(rng.integers(1, T + 1))
        bank, _, _ = append_info(bank, tok, act, ins, succ, 0, length)
        history.append((not succ, length))
    h = host(bank)
    kept = sorted((not s, n) for s, n, v, t in zip(h["rollout_success"], h["rollout_length"],
                                                   h["rollout_valid"], h["rollout_task"]) if v and t == 0)
    assert kept == sorted(history)[:3]


def test_global_eviction_when_full(append_info):
    rng = np.random.default_rng(7)
    bank = new_bank(vol=None, retention="fifo")
    for i in range(R):
        tok, act, ins = rollout(rng)
        bank, admitted, slot = append_info(bank, tok, act, ins, True, i % TASKS, T)
        assert bool(admitted) and int(slot) == i
    tok, act, ins = rollout(rng)
    bank, admitted, slot = append_info(bank, tok, act, ins, False, 2, 2)  # full: evict the oldest (slot 0)
    assert bool(admitted) and int(slot) == 0
    assert int(bank.rollout_uid[0]) == R and int(bank.rollout_task[0]) == 2
    valid = np.asarray(bank.valid)
    assert valid[:2].all() and not valid[2:SLOT].any()  # the evicted rollout's remaining rows are gone
    assert int(B.num_rollouts(bank)) == R and int(B.num_rows(bank)) == (R - 1) * T + 2
    assert int(bank.successor[1]) == -1 and (np.asarray(bank.rollout_id)[2:SLOT] == -1).all()


# ---------------------------------------------------------------------------------------------------------
# reservoir statistics (vmap over independent banks)
# ---------------------------------------------------------------------------------------------------------

RES_SEEDS, RES_OFFERS, RES_VOL = 4000, 16, 3


@pytest.fixture(scope="module")
def reservoir_runs():
    """RES_SEEDS independent banks (vmapped), each offered RES_OFFERS rollouts of one task."""
    base = B.create(4, (1, 2), (1, 1), 1, 4, vol=RES_VOL, retention="reservoir")
    keys = jax.random.split(jax.random.PRNGKey(1234), RES_SEEDS)
    ones = jnp.ones((RES_OFFERS,), jnp.int32)

    def run(key):
        bank = base.replace(rng=key)
        bank, admitted, slots = B.append_rollouts_info(
            bank, jnp.ones((RES_OFFERS, 1, 1, 2)), jnp.zeros((RES_OFFERS, 1, 1, 1)), jnp.zeros((RES_OFFERS, 1)),
            jnp.ones((RES_OFFERS,), bool), 0 * ones, ones)
        return admitted, bank.rollout_uid, bank.task_seen

    admitted, uids, seen = jax.jit(jax.vmap(run))(keys)
    return np.asarray(admitted), np.asarray(uids), np.asarray(seen)


def z_scores(counts, n, p):
    return (counts - n * p) / np.sqrt(n * p * (1 - p))


def test_reservoir_admission_frequency(reservoir_runs):
    """The n-th offer is admitted with probability vol / n (binomial z-test, |z| < 4.5 at every n)."""
    admitted, _, seen = reservoir_runs
    assert (seen == RES_OFFERS).all()
    assert admitted[:, :RES_VOL].all()  # the first vol offers fill the reservoir
    n = np.arange(RES_VOL + 1, RES_OFFERS + 1)
    z = z_scores(admitted[:, RES_VOL:].sum(0), RES_SEEDS, RES_VOL / n)
    assert np.abs(z).max() < 4.5, z
    # the margin can fail: vol / (n + 1) would be rejected
    z_wrong = z_scores(admitted[:, RES_VOL:].sum(0), RES_SEEDS, RES_VOL / (n + 1))
    assert np.abs(z_wrong).max() > 4.5


def test_reservoir_final_sample_is_uniform(reservoir_runs):
    """Algorithm R: every offered rollout ends in the final sample with probability vol / N."""
    admitted, uids, _ = reservoir_runs
    uid_of_offer = np.where(admitted, np.cumsum(admitted, axis=1) - 1, -2)
    kept = (uid_of_offer[:, :, None] == uids[:, None, :]).any(-1)  # [seeds, offers]
    assert (kept.sum(1) == RES_VOL).all()
    z = z_scores(kept.sum(0), RES_SEEDS, RES_VOL / RES_OFFERS)
    assert np.abs(z).max() < 4.5, z


# ---------------------------------------------------------------------------------------------------------
# batched append == sequential; vmap over banks
# ---------------------------------------------------------------------------------------------------------


def test_append_rollouts_equals_sequential(append_info, append_batch):
    retention, vol = "reservoir", 3
    rng = np.random.default_rng(8)
    nb = 7
    tok = rng.normal(size=(nb, T, L, C)).astype(np.float32)
    act = rng.normal(size=(nb, T, TA, DA)).astype(np.float32)
    ins = rng.normal(size=(nb, DL)).astype(np.float32)
    succ, tasks = rng.random(nb) < 0.5, rng.integers(TASKS, size=nb)
    lengths, admit = rng.integers(0, T + 1, size=nb), rng.random(nb) < 0.8
    seq = new_bank(vol=vol, retention=retention, seed=3)
    for _ in range(3):  # the batch three times: later passes hit the cap and a full bank
        batched, admitted, slots = append_batch(seq, tok, act, ins, succ, tasks, lengths, admit)
        for i in range(nb):
            length = int(lengths[i]) if admit[i] else 0
            seq, a, s = append_info(seq, tok[i], act[i], ins[i], bool(succ[i]), int(tasks[i]), length)
            assert (bool(admitted[i]), int(slots[i])) == (bool(a), int(s))
        assert_banks_equal(batched, seq)
    assert int(B.num_rollouts(seq)) == R and not np.asarray(admitted).all()  # full bank, some rejected


def test_vmap_over_banks(append_info):
    rng = np.random.default_rng(9)
    banks = [fill(append_info, new_bank(vol=3), rng, 5)[0] for _ in range(3)]
    stacked = jax.tree.map(lambda *x: np.stack(x), *banks)
    tok = rng.normal(size=(3, T, L, C)).astype(np.float32)
    act = rng.normal(size=(3, T, TA, DA)).astype(np.float32)
    ins = rng.normal(size=(3, DL)).astype(np.float32)
    succ, tasks, lengths = np.array([True, False, True]), np.array([0, 1, 2]), np.array([6, 2, 0])
    out = host(jax.jit(jax.vmap(B.append_rollout))(stacked, tok, act, ins, succ, tasks, lengths))
    for i, b in enumerate(banks):
        single = host(append_info(b, tok[i], act[i], ins[i], bool(succ[i]), int(tasks[i]), int(lengths[i]))[0])
        for k in ALL_FIELDS:
            np.testing.assert_array_equal(out[k][i], single[k], err_msg=k)


# ---------------------------------------------------------------------------------------------------------
# save / load
# ---------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def filled_bank(append_info):
    bank, _ = fill(append_info, new_bank(vol=3, retention="reservoir", seed=11), np.random.default_rng(10), 14,
                   tasks=2)  # at most 6 of the 8 slots: the saved bank has empty slots too
    assert 0 < int(B.num_rollouts(bank)) < R
    return bank


def test_save_load_round_trip(tmp_path, filled_bank, append_info):
    BIO.save(filled_bank, tmp_path / "bank")
    loaded = BIO.load(tmp_path / "bank")
    assert_banks_equal(loaded, filled_bank)
    assert sorted(os.listdir(tmp_path)) == ["bank"]  # no temp dir left behind
    # the paper's layout: one JSON line per stored step, naming an array file and a row in it
    lines = (tmp_path / "bank" / "steps.jsonl").read_text().splitlines()
    assert len(lines) == int(B.num_rows(filled_bank))
    tokens = np.load(tmp_path / "bank" / "tokens.npy")
    h = host(filled_bank)
    for line in lines:
        rec = json.loads(line)
        assert set(rec) >= {"rollout_id", "step_idx", "task", "file", "row"}
        row = int(np.flatnonzero((h["rollout_id"] == rec["rollout_id"]) & (h["step_idx"] == rec["step_idx"]))[0])
        np.testing.assert_array_equal(np.load(tmp_path / "bank" / rec["file"])[rec["row"]], h["tokens"][row])
        np.testing.assert_array_equal(tokens[rec["row"]], h["tokens"][row])
    # the loaded bank continues exactly like the original (cursor, counters, rng restored)
    tok, act, ins = rollout(np.random.default_rng(12))
    a = append_info(filled_bank, tok, act, ins, True, 1, 4)
    b = append_info(loaded, tok, act, ins, True, 1, 4)
    assert_banks_equal(a[0], b[0])
    assert bool(a[1]) == bool(b[1]) and int(a[2]) == int(b[2])


def test_save_load_empty_bank_and_overwrite(tmp_path, filled_bank):
    empty = new_bank(vol=2, retention="fifo", seed=4)
    BIO.save(empty, tmp_path / "bank")
    assert_banks_equal(BIO.load(tmp_path / "bank"), empty)
    BIO.save(filled_bank, tmp_path / "bank")  # overwrite an existing bank
    assert_banks_equal(BIO.load(tmp_path / "bank"), filled_bank)
    assert sorted(os.listdir(tmp_path)) == ["bank"]


def test_save_load_bfloat16_tokens(tmp_path):
    rng = np.random.default_rng(13)
    bank = new_bank(token_dtype=jnp.bfloat16)
    tok, act, ins = rollout(rng)
    bank = jax.jit(B.append_rollout)(bank, tok, act, ins, True, 0, 5)
    BIO.save(bank, tmp_path / "bank")
    loaded = BIO.load(tmp_path / "bank")
    assert loaded.tokens.dtype == jnp.bfloat16
    assert_banks_equal(loaded, bank)


def test_interrupted_save_leaves_old_bank(tmp_path, filled_bank, monkeypatch):
    empty = new_bank(vol=2, retention="reservoir")
    BIO.save(empty, tmp_path / "bank")

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(BIO, "_write_jsonl", boom)
    with pytest.raises(KeyboardInterrupt):
        BIO.save(filled_bank, tmp_path / "bank")
    assert sorted(os.listdir(tmp_path)) == ["bank"]
    assert_banks_equal(BIO.load(tmp_path / "bank"), empty)


# --- corruption: every case raises BankFormatError naming the file --------------------------------------


def _unlink(file):
    return file, lambda d: (d / file).unlink()


def _truncate(file, nbytes):
    return file, lambda d: (d / file).write_bytes((d / file).read_bytes()[:-nbytes])


def _lines(file, edit):
    def corrupt(d):
        lines = (d / file).read_text().splitlines()
        (d / file).write_text("".join(line + "\n" for line in edit(lines)))
    return file, corrupt


def _json_field(jsonl, index, **changes):
    def edit(lines):
        rec = json.loads(lines[index])
        rec.update(changes)
        lines[index] = json.dumps(rec)
        return lines
    return _lines(jsonl, edit)


def _npy(file, make):
    return file, lambda d: np.save(d / file, make(np.load(d / file)))


def _flip(file, back=5):
    """One byte of the file's data flipped (``back`` bytes from its end): every structural check still passes."""
    def corrupt(d):
        data = bytearray((d / file).read_bytes())
        data[-back] ^= 0x40
        (d / file).write_bytes(bytes(data))
    return file, corrupt


def _meta_field(blamed="meta.json", **changes):
    def corrupt(d):
        meta = json.loads((d / "meta.json").read_text())
        meta.update(changes)
        (d / "meta.json").write_text(json.dumps(meta))
    return blamed, corrupt


CORRUPTIONS = {
    **{f"missing_{f}": _unlink(f) for f in ("meta.json", "steps.jsonl", "rollouts.jsonl", "keys.npy", "tokens.npy",
                                            "actions.npy", "instructions.npy")},
    "truncated_steps": _truncate("steps.jsonl", 9),
    "truncated_rollouts": _truncate("rollouts.jsonl", 5),
    "truncated_tokens": _truncate("tokens.npy", 7),
    "truncated_meta": _truncate("meta.json", 40),
    "malformed_step_line": _lines("steps.jsonl", lambda ls: ls[:1] + ['{"rollout_id": 1,'] + ls[2:]),
    "dropped_step_line": _lines("steps.jsonl", lambda ls: ls[:-1]),
    "row_out_of_range": _json_field("steps.jsonl", 0, row=10_000),
    "negative_row": _json_field("steps.jsonl", 1, row=-1),
    "duplicate_row": _json_field("steps.jsonl", 1, row=0),
    "unknown_rollout": _json_field("steps.jsonl", 0, rollout_id=999),
    "wrong_task": _json_field("steps.jsonl", 0, task=TASKS + 5),
    "string_field": _json_field("steps.jsonl", 0, step_idx="0"),
    "wrong_feature_file": _json_field("steps.jsonl", 2, file="other.npy"),
    "slot_out_of_range": _json_field("rollouts.jsonl", 0, slot=R),
    "bad_success": _json_field("rollouts.jsonl", 0, success=1),
    "tokens_shape": _npy("tokens.npy", lambda a: np.zeros(a.shape[:-1] + (C + 1,), a.dtype)),
    "actions_rows": _npy("actions.npy", lambda a: a[:1]),
    "keys_dtype": _npy("keys.npy", lambda a: a.astype(np.float64)),
    "not_npy": ("instructions.npy", lambda d: (d / "instructions.npy").write_bytes(b"garbage")),
    "wrong_version": _meta_field(version=99),
    "wrong_format": _meta_field(format="something-else"),
    "meta_capacity": _meta_field(capacity=CAP + 1),
    "meta_counts": _meta_field("keys.npy", num_rows=3),  # the first file that disagrees with meta.json is named
    "flipped_token_byte": _flip("tokens.npy"),  # found by the CRC-32 meta.json records
    "flipped_instruction_byte": _flip("instructions.npy"),
}


@pytest.fixture(scope="module")
def saved_dir(tmp_path_factory, filled_bank):
    d = tmp_path_factory.mktemp("saved") / "bank"
    BIO.save(filled_bank, d)
    return d


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_corruption_raises_bank_format_error(tmp_path, saved_dir, case):
    file, corrupt = CORRUPTIONS[case]
    d = tmp_path / "bank"
    shutil.copytree(saved_dir, d)
    BIO.load(d)  # the pristine copy loads
    corrupt(d)
    with pytest.raises(BIO.BankFormatError, match=file.replace(".", r"\.")) as info:
        BIO.load(d)
    assert isinstance(info.value, ValueError)
    assert str(info.value).startswith(file + ":"), str(info.value)


def test_load_missing_directory(tmp_path):
    with pytest.raises(BIO.BankFormatError, match=r"meta\.json"):
        BIO.load(tmp_path / "nope")


def test_a_bank_saved_before_checksums_were_recorded_loads(tmp_path, saved_dir, filled_bank):
    d = tmp_path / "bank"
    shutil.copytree(saved_dir, d)
    meta = json.loads((d / "meta.json").read_text())
    assert set(meta.pop("crc32")) == set(meta["files"].values())  # every other file is covered
    (d / "meta.json").write_text(json.dumps(meta))
    loaded = BIO.load(d)
    assert int(loaded.num_inserted) == int(filled_bank.num_inserted)
