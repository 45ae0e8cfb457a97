"""Deployment sites and executed actions in the experience bank (efn_jax.memory.bank) and site-scoped retrieval
(efn_jax.retrieval.retrieval, Sec. 3.4).

* ``executed`` (a_t = a0_t + Delta a) and ``rollout_site`` round-trip through append (one and batched) and save ->
  load (format version 2); a version-1 bank directory loads with executed = actions and site 0.
* A bank of several sites answers a query scoped to site s, for every shortlist impl, exactly as a bank built
  from site s's rollouts alone answers it unscoped (the site restriction precedes the instruction filter's
  top-n and L-bar); a site without rollouts gives valid=False; a float64 NumPy reference of the masked scores.
* ``retrieve_sharded`` with sites equals ``retrieve``: in process on a 1-device mesh, and (slow) on 4 fake CPU
  devices in a subprocess (this file run as a script, as tests/test_parallel.py does).

Tiny shapes, shared jitted functions (module-scoped fixtures) so that each program compiles once.
"""
import dataclasses
import json
import os
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

from efn_jax.memory import bank as B
from efn_jax.memory import bank_io as BIO
from efn_jax.retrieval.retrieval import TIE_BREAK, RetrievalConfig, instruction_filter, retrieve, retrieve_sharded

L, C, TA, DA, DL = 2, 8, 2, 3, 4
SLOT, R, TASKS, SITES = 5, 12, 2, 3
CAP = SLOT * R
EMPTY_SITE = SITES  # no rollout was collected there
Q = 3  # queries per site
# top_n_rollouts = 2 < the 6 rollouts each task has over all sites (2 per site): masking after the filter's
# top-n would leave most sites with fewer candidates than the bank of that site alone
CONFIGS = {"filter": RetrievalConfig(k=4, top_n_rollouts=2, lam=0.8, top_k_block=7),
           "no_filter": RetrievalConfig(k=4, use_instruction_filter=False, lam=0.8, top_k_block=7)}
IMPLS = ("two_stage", "plain", "vmap", "pallas_interpret")  # "pallas" is "two_stage" off a GPU
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEVICES = 4


def new_bank():
    return B.create(CAP, (L, C), (TA, DA), DL, R, num_tasks=TASKS)


def leaves(bank) -> dict:
    """Every array field of the bank, host-side, by name."""
    return {f.name: np.asarray(getattr(bank, f.name)) for f in dataclasses.fields(bank)
            if f.metadata.get("pytree_node", True)}


def assert_banks_equal(a, b, skip=()):
    la, lb = leaves(a), leaves(b)
    assert la.keys() == lb.keys()
    for name in la.keys() - set(skip):
        assert la[name].dtype == lb[name].dtype and la[name].shape == lb[name].shape, name
        np.testing.assert_array_equal(la[name], lb[name], err_msg=name)
    assert (a.slot_len, a.vol, a.retention, a.num_tasks) == (b.slot_len, b.vol, b.retention, b.num_tasks)


def make_rollouts(seed=0):
    """R rollouts, rollout i at site i % SITES of task (i // SITES) % TASKS (every (site, task) pair twice); the
    rollouts of a task share one instruction embedding, as the offline bank's do."""
    rng = np.random.default_rng(seed)
    i = np.arange(R)
    task = (i // SITES) % TASKS
    instructions = rng.normal(size=(TASKS, DL)).astype(np.float32)
    actions = rng.normal(size=(R, SLOT, TA, DA)).astype(np.float32)
    return dict(tokens=rng.normal(size=(R, SLOT, L, C)).astype(np.float32), actions=actions,
                instructions=instructions[task], success=rng.integers(0, 2, R).astype(bool), task=task.astype(np.int32),
                length=rng.integers(2, SLOT + 1, R).astype(np.int32),
                executed=actions + 0.1 * rng.normal(size=actions.shape).astype(np.float32),
                site=(i % SITES).astype(np.int32), task_instructions=instructions)


@pytest.fixture(scope="module")
def retrieve_fn():
    return jax.jit(retrieve, static_argnames=("config", "deterministic"))


def build(append_batch, ro, admit=None):
    """(bank, slot of each rollout or -1): the rollouts offered in order, those with ``admit`` only."""
    admit = np.ones(R, bool) if admit is None else admit  # one program for every call
    bank, _, slots = append_batch(new_bank(), ro["tokens"], ro["actions"], ro["instructions"], ro["success"],
                                  ro["task"], ro["length"], admit, executed=ro["executed"], sites=ro["site"])
    return bank, np.asarray(slots)


# ----------------------------------------------------------------------------------------------- bank fields


def test_executed_and_site_round_trip_through_append_and_save_load(tmp_path, append_info, append_batch):
    ro = make_rollouts(1)
    bank, slots = build(append_batch, ro)
    assert np.all(slots == np.arange(R))
    h = leaves(bank)
    for i in range(R):
        rows = slice(i * SLOT, (i + 1) * SLOT)
        live = np.arange(SLOT) < ro["length"][i]
        np.testing.assert_array_equal(h["executed"][rows][live], ro["executed"][i][live])
        np.testing.assert_array_equal(h["actions"][rows][live], ro["actions"][i][live])
        assert not h["executed"][rows][~live].any()
    np.testing.assert_array_equal(h["rollout_site"], ro["site"])
    # without executed / sites (the positional calls of before): executed = the latent actions, site 0
    empty = leaves(new_bank())
    assert not empty["executed"].any() and np.all(empty["rollout_site"] == -1)
    plain, _, _ = append_batch(new_bank(), *(ro[k] for k in ("tokens", "actions", "instructions", "success",
                                                             "task", "length")))
    np.testing.assert_array_equal(np.asarray(plain.executed), np.asarray(plain.actions))
    assert_banks_equal(plain, bank, skip=("executed", "rollout_site"))
    np.testing.assert_array_equal(np.asarray(plain.rollout_site), np.zeros(R, np.int32))
    # one rollout, into the free slot R - 1 of a bank of R - 1 rollouts
    part, _, _ = append_batch(new_bank(), *(ro[k] for k in ("tokens", "actions", "instructions", "success",
                                                            "task", "length")),
                              np.arange(R) < R - 1, executed=ro["executed"], sites=ro["site"])
    last = [ro[k][-1] for k in ("tokens", "actions", "instructions", "success", "task", "length")]
    one, admitted, slot = append_info(part, *last, executed=ro["executed"][-1], site=ro["site"][-1])
    assert bool(admitted) and int(slot) == R - 1
    assert_banks_equal(one, bank, skip=("task_seen",))  # the batch offered the last rollout twice
    # save -> load is exact; version 2 writes executed.npy and a "site" per rollout line
    BIO.save(bank, tmp_path / "bank")
    assert_banks_equal(BIO.load(tmp_path / "bank"), bank)
    assert json.loads((tmp_path / "bank" / "meta.json").read_text())["version"] == BIO.FORMAT_VERSION == 2
    lines = [json.loads(x) for x in (tmp_path / "bank" / "rollouts.jsonl").read_text().splitlines()]
    assert [x["site"] for x in lines] == ro["site"].tolist()
    np.testing.assert_array_equal(np.load(tmp_path / "bank" / "executed.npy"),
                                  np.concatenate([ro["executed"][i][:n] for i, n in enumerate(ro["length"])]))
    with pytest.raises(ValueError, match="executed must be"):
        B.append_rollout_info(new_bank(), ro["tokens"][0], ro["actions"][0], ro["instructions"][0], True, 0,
                              executed=ro["executed"][0, :2])


def downgrade_to_v1(d):
    """Rewrite a saved bank directory in the version-1 layout (no executed.npy, no "site")."""
    (d / "executed.npy").unlink()
    lines = [json.loads(x) for x in (d / "rollouts.jsonl").read_text().splitlines()]
    (d / "rollouts.jsonl").write_text("".join(json.dumps({k: v for k, v in x.items() if k != "site"}) + "\n"
                                              for x in lines))
    meta = json.loads((d / "meta.json").read_text())
    meta["version"] = 1
    del meta["dtypes"]["executed"], meta["files"]["executed"], meta["crc32"]  # version 1 recorded no CRC-32
    (d / "meta.json").write_text(json.dumps(meta))


def _edit_rollout_line(d, **changes):
    lines = (d / "rollouts.jsonl").read_text().splitlines()
    record = {k: v for k, v in {**json.loads(lines[0]), **changes}.items() if v is not None}
    lines[0] = json.dumps(record)
    (d / "rollouts.jsonl").write_text("".join(x + "\n" for x in lines))


def test_version_1_bank_loads_with_executed_as_actions_and_site_0(tmp_path, append_batch):
    bank, _ = build(append_batch, make_rollouts(2))
    BIO.save(bank, tmp_path / "v1")
    downgrade_to_v1(tmp_path / "v1")
    old = BIO.load(tmp_path / "v1")
    assert_banks_equal(old, bank, skip=("executed", "rollout_site"))
    np.testing.assert_array_equal(np.asarray(old.executed), np.asarray(old.actions))
    np.testing.assert_array_equal(np.asarray(old.rollout_site), np.where(np.asarray(bank.rollout_valid), 0, -1))
    BIO.save(old, tmp_path / "again")  # and it saves as version 2
    assert_banks_equal(BIO.load(tmp_path / "again"), old)
    # version 2 needs both; the error names the file
    corruptions = [("executed.npy", lambda d: (d / "executed.npy").unlink()),
                   ("executed.npy", lambda d: np.save(d / "executed.npy", np.load(d / "executed.npy")[:1])),
                   ("rollouts.jsonl", lambda d: _edit_rollout_line(d, site=None)),
                   ("rollouts.jsonl", lambda d: _edit_rollout_line(d, site="1"))]
    for i, (file, corrupt) in enumerate(corruptions):
        d = tmp_path / f"bad{i}"
        BIO.save(bank, d)
        corrupt(d)
        with pytest.raises(BIO.BankFormatError) as info:
            BIO.load(d)
        assert str(info.value).startswith(file + ":"), str(info.value)


# ----------------------------------------------------------------------------------------------- retrieval


@pytest.fixture(scope="module")
def site_banks(append_batch):
    """The bank of all sites, one bank per site (the same rollouts offered in the same order, only that site's
    admitted; the same capacity), the map of the site bank's rows to the all-sites bank's rows, and queries
    [SITES + 1, Q] (the last row at a site without rollouts)."""
    ro = make_rollouts(3)
    whole, slots = build(append_batch, ro)
    singles, to_whole = [], []
    for s in range(SITES + 1):
        single, single_slots = build(append_batch, ro, admit=ro["site"] == s)
        rows = np.full(CAP, -1, np.int64)
        for i in np.flatnonzero(single_slots >= 0):
            rows[single_slots[i] * SLOT + np.arange(SLOT)] = slots[i] * SLOT + np.arange(SLOT)
        singles.append(single)
        to_whole.append(rows)
    rng = np.random.default_rng(4)
    keys = rng.normal(size=(SITES + 1, Q, C)).astype(np.float32)
    tasks = rng.integers(0, TASKS, size=(SITES + 1, Q))
    instr = ro["task_instructions"][tasks] + 0.01 * rng.normal(size=(SITES + 1, Q, DL)).astype(np.float32)
    sites = np.broadcast_to(np.arange(SITES + 1, dtype=np.int32)[:, None], (SITES + 1, Q))
    return dict(whole=whole, singles=singles, to_whole=to_whole, keys=keys, instr=instr, sites=sites)


def reference_scores(bank, query, instruction, cfg, site):
    """float64 s-tilde over all rows for one query scoped to ``site``, -inf where a row is no candidate: the
    site's rollouts, then the top-n of cos(l*, l) + the tie-break of ``instruction_filter``, then L-bar."""
    b = jax.tree.map(np.asarray, bank)
    unit = lambda x: x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-6)
    icos = unit(b.rollout_instruction.astype(np.float64)) @ unit(np.asarray(instruction, np.float64))
    icos += TIE_BREAK * (0.5 * b.rollout_success + 0.5 * (1.0 - b.rollout_length / SLOT))
    icos[~(b.rollout_valid & (b.rollout_site == site))] = -np.inf
    keep = np.argsort(-icos, kind="stable")[: cfg.top_n_rollouts] if cfg.use_instruction_filter else np.arange(R)
    keep = keep[np.isfinite(icos[keep])]
    slot = np.arange(CAP) // SLOT
    cos = b.keys.astype(np.float64) @ unit(np.asarray(query, np.float64))
    lbar = b.rollout_length[keep].astype(np.float64).mean()
    score = cfg.lam * cos + (1 - cfg.lam) * np.exp(-cfg.beta * b.rollout_length / lbar)[slot]
    score[~(b.valid & (b.successor >= 0) & np.isin(slot, keep))] = -np.inf
    return score


def test_the_site_restriction_precedes_the_filter_top_n(site_banks):
    """Guard of the setup: the unscoped filter's top-n, cut to a site afterwards, leaves a site short."""
    whole, instr, n = site_banks["whole"], site_banks["instr"], CONFIGS["filter"].top_n_rollouts
    site = np.asarray(whole.rollout_site)
    filter_fn = jax.jit(instruction_filter, static_argnums=2)
    after = [int(np.sum(np.asarray(filter_fn(whole, instr[s, 0], n)) & (site == s))) for s in range(SITES)]
    before = [int(np.sum(filter_fn(whole, instr[s, 0], n, s))) for s in range(SITES)]
    assert min(after) < n and before == [n] * SITES


# every impl with the instruction filter; two_stage (per-query terms) and vmap (candidate_scores) without it; the
# default suite runs the default impl and the pallas kernel (it masks through its own bias), the rest are slow
_SLOW = pytest.mark.slow
@pytest.mark.parametrize("impl, name", [
    ("two_stage", "filter"), ("pallas_interpret", "filter"), pytest.param("plain", "filter", marks=_SLOW),
    pytest.param("vmap", "filter", marks=_SLOW), pytest.param("two_stage", "no_filter", marks=_SLOW),
    ("vmap", "no_filter")])
def test_site_scoped_retrieval_equals_the_bank_of_that_site(site_banks, retrieve_fn, impl, name):
    cfg = dataclasses.replace(CONFIGS[name], impl=impl)
    sb, key = site_banks, jax.random.key(5)
    # the rows, validity and order must agree exactly; scores and probabilities to the last bits only: the Pallas
    # kernel's dot products round with its tiles, which follow the query batch (SITES + 1 rows here, one there),
    # and XLA may vectorise the batched program's softmax differently from the single query's (seen: 1.4e-7)
    same = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    got = retrieve_fn(sb["whole"], sb["keys"], sb["instr"], key, cfg, deterministic=True, site=sb["sites"])
    got = jax.tree.map(np.asarray, got)
    for s in range(SITES + 1):
        want = jax.tree.map(np.asarray, retrieve_fn(sb["singles"][s], sb["keys"][s], sb["instr"][s], key, cfg,
                                                    deterministic=True))
        finite = np.isfinite(want.topk_scores)
        np.testing.assert_array_equal(np.isfinite(got.topk_scores[s]), finite)
        np.testing.assert_array_equal(got.valid[s], want.valid)
        np.testing.assert_array_equal(got.topk_rows[s][finite], sb["to_whole"][s][want.topk_rows[finite]])
        same(got.topk_probs[s], want.topk_probs)
        same(got.topk_scores[s][finite], want.topk_scores[finite])
        v = want.valid
        np.testing.assert_array_equal(got.row[s][v], sb["to_whole"][s][want.row[v]])
        np.testing.assert_array_equal(got.successor[s][v], sb["to_whole"][s][want.successor[v]])
        if s == EMPTY_SITE:
            assert not got.valid[s].any() and not got.topk_probs[s].any() and not got.row[s].any()
        else:
            assert got.valid[s].all()
    # float64 reference for one query of site 1
    score = reference_scores(sb["whole"], sb["keys"][1, 0], sb["instr"][1, 0], cfg, 1)
    top = np.argsort(-score, kind="stable")[: cfg.k]
    top = top[np.isfinite(score[top])]
    np.testing.assert_array_equal(got.topk_rows[1, 0][: len(top)], top)
    np.testing.assert_allclose(got.topk_scores[1, 0][: len(top)], score[top], rtol=1e-5, atol=1e-6)
    p = np.exp((score[top] - score[top].max()) / cfg.temperature)
    np.testing.assert_allclose(got.topk_probs[1, 0][: len(top)], p / p.sum(), atol=1e-5)


def test_a_scalar_site_broadcasts_and_a_bad_site_shape_raises(site_banks, retrieve_fn):
    sb, cfg, key = site_banks, CONFIGS["filter"], jax.random.key(5)
    scalar = retrieve_fn(sb["whole"], sb["keys"][1], sb["instr"][1], key, cfg, deterministic=True, site=1)
    want = retrieve_fn(sb["singles"][1], sb["keys"][1], sb["instr"][1], key, cfg, deterministic=True)
    finite = np.isfinite(np.asarray(want.topk_scores))
    assert finite[:, 0].all()
    np.testing.assert_array_equal(np.isfinite(np.asarray(scalar.topk_scores)), finite)
    np.testing.assert_array_equal(np.asarray(scalar.topk_rows)[finite],
                                  sb["to_whole"][1][np.asarray(want.topk_rows)[finite]])
    np.testing.assert_array_equal(np.asarray(scalar.topk_probs), np.asarray(want.topk_probs))
    with pytest.raises(ValueError, match="site of shape"):
        retrieve(sb["whole"], sb["keys"][1], sb["instr"][1], key, cfg, site=np.ones(Q + 1, np.int32))


def sharded_and_whole(bank, keys, instr, sites, cfg, mesh):
    """(retrieve_sharded over ``mesh``, retrieve on the whole bank), flat queries split over the devices."""
    from jax.sharding import PartitionSpec as P

    from efn_jax.learning.sharding import DATA, bank_specs, put

    n = mesh.devices.size
    specs = bank_specs(bank, sharded=True)
    rngs = jax.random.split(jax.random.key(8), n)

    def run(whole, part, keys, instr, sites, rngs):
        sharded = jax.shard_map(
            lambda b, x, l, s, r: retrieve_sharded(b, x, l, r[0], cfg, deterministic=False, axis_name=DATA, site=s),
            mesh=mesh, in_specs=(specs, P(DATA), P(DATA), P(DATA), P(DATA)), out_specs=P(DATA))(
            part, keys, instr, sites, rngs)
        split = lambda x: x.reshape((n, -1) + x.shape[1:])
        ref = jax.vmap(lambda x, l, s, r: retrieve(whole, x, l, r, cfg, site=s))(
            split(keys), split(instr), split(sites), rngs)
        return sharded, jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), ref)

    return jax.jit(run)(bank, put(bank, specs, mesh), keys, instr, sites, rngs)


def assert_sharded_matches(sharded, whole):
    for field in ("row", "successor", "topk_rows", "valid"):
        np.testing.assert_array_equal(np.asarray(getattr(sharded, field)), np.asarray(getattr(whole, field)))
    np.testing.assert_allclose(np.asarray(sharded.topk_probs), np.asarray(whole.topk_probs), atol=1e-6)


def test_retrieve_sharded_with_sites_on_one_device(site_banks):
    from efn_jax.learning.sharding import make_mesh

    sb = site_banks
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    sharded, whole = sharded_and_whole(sb["whole"], flat(sb["keys"]), flat(sb["instr"]), flat(sb["sites"]),
                                       CONFIGS["filter"], make_mesh(1))
    assert_sharded_matches(sharded, whole)
    assert not np.asarray(whole.valid)[-Q:].any() and np.asarray(whole.valid)[:-Q].all()


def work_sharded(out_dir):
    """Worker (4 fake CPU devices): retrieve_sharded with sites and retrieve on the whole bank, every config."""
    from efn_jax.learning.sharding import make_mesh

    assert jax.device_count() == DEVICES, jax.devices()
    ro = make_rollouts(3)
    bank, _ = build(jax.jit(B.append_rollouts_info), ro)
    rng = np.random.default_rng(9)
    q = 2 * DEVICES * (SITES + 1)
    keys = np.asarray(bank.keys)[rng.integers(0, CAP, q)] + 0.01 * rng.normal(size=(q, C)).astype(np.float32)
    instr = ro["task_instructions"][rng.integers(0, TASKS, q)]
    sites = (np.arange(q) % (SITES + 1)).astype(np.int32)
    arrays = {}
    for name, cfg in CONFIGS.items():
        for tag, out in zip(("sharded", "whole"), sharded_and_whole(bank, keys, instr, sites, cfg,
                                                                    make_mesh(DEVICES))):
            arrays.update({f"{name}/{tag}/{f}": np.asarray(v) for f, v in out._asdict().items()})
    np.savez(os.path.join(out_dir, "arrays.npz"), **arrays)


@pytest.mark.slow
def test_retrieve_sharded_with_sites_on_four_devices(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}").strip()
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), str(tmp_path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    with np.load(tmp_path / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    for name in CONFIGS:
        part = lambda tag: types.SimpleNamespace(**{k.split("/")[-1]: v for k, v in arrays.items()
                                                    if k.startswith(f"{name}/{tag}/")})
        assert_sharded_matches(part("sharded"), part("whole"))
        valid = part("whole").valid
        assert valid.any() and not valid[SITES::SITES + 1].any()  # every 4th query is at the empty site


if __name__ == "__main__":
    work_sharded(sys.argv[1])
