"""Retrieval (Sec. 3.2, 3.4) against a float64 NumPy reference, sampling statistics and invariants."""
import dataclasses
import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from efn_jax import RetrievalConfig, mean_max_key, retrieve
from efn_jax.config import IMPLS
from efn_jax.memory import bank as bank_lib
from efn_jax.retrieval import topk

L, C, TA, DA, DL = 4, 16, 2, 3, 8
SLOT, ROLLOUTS = 10, 12
CFG = RetrievalConfig(k=5, temperature=0.05, top_n_rollouts=3, lam=0.8, beta=1.0)


@pytest.fixture
def rng(request):
    return np.random.default_rng(zlib.crc32(request.node.name.encode()))


@pytest.fixture(scope="module")
def append():
    return jax.jit(bank_lib.append_rollout)


@pytest.fixture(scope="module")
def retrieve_fn():
    return jax.jit(retrieve, static_argnames=("config", "deterministic"))


def build_bank(rng, append, lengths, instructions, tokens=None):
    bank = bank_lib.create(SLOT * ROLLOUTS, (L, C), (TA, DA), DL, ROLLOUTS, num_tasks=len(lengths))
    for i, (n, instr) in enumerate(zip(lengths, instructions)):
        toks = rng.normal(size=(SLOT, L, C)).astype(np.float32) if tokens is None else tokens[i]
        acts = rng.normal(size=(SLOT, TA, DA)).astype(np.float32)
        bank = append(bank, toks, acts, instr, True, i, n)
    return bank


def reference(bank, query, instruction, cfg):
    """Independent float64 reference of the retrieval distribution: (rows best first, probs)."""
    score = reference_scores(bank, query, instruction, cfg)
    top = np.argsort(-score, kind="stable")[: cfg.k]
    top = top[np.isfinite(score[top])]
    logits = score[top] / cfg.temperature
    p = np.exp(logits - logits.max()) if len(top) else logits
    return top, p / p.sum()


def reference_scores(bank, query, instruction, cfg):
    """float64 s-tilde over all rows, -inf where a row is no candidate."""
    b = jax.tree.map(np.asarray, bank)
    unit = lambda x: x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-6)
    icos = unit(b.rollout_instruction.astype(np.float64)) @ unit(np.asarray(instruction, np.float64))
    icos[~b.rollout_valid] = -np.inf
    keep = np.argsort(-icos, kind="stable")[: cfg.top_n_rollouts] if cfg.use_instruction_filter else \
        np.arange(len(icos))
    keep = keep[np.isfinite(icos[keep])]
    slot = np.arange(b.keys.shape[0]) // SLOT
    cand = b.valid & (b.successor >= 0) & np.isin(slot, keep)
    cos = b.keys.astype(np.float64) @ unit(np.asarray(query, np.float64))
    if cfg.use_efficiency_prior and len(keep):
        lbar = b.rollout_length[keep].astype(np.float64).mean() if cfg.ref_length is None else cfg.ref_length
        prior = np.exp(-cfg.beta * b.rollout_length.astype(np.float64) / lbar)[slot]
        score = cfg.lam * cos + (1 - cfg.lam) * prior
    else:
        score = cos
    score[~cand] = -np.inf
    return score


def random_setup(rng, append, n_tasks=6):
    lengths = rng.integers(3, SLOT + 1, size=n_tasks)
    instructions = rng.normal(size=(n_tasks, DL)).astype(np.float32)
    return build_bank(rng, append, lengths, instructions), instructions


@pytest.mark.parametrize("field, value, message", [
    ("temperature", 0.0, "positive temperature"), ("k", 0, "positive k"), ("top_n_rollouts", 0, "top_n_rollouts"),
    ("ref_length", -1.0, "ref_length"), ("lam", 1.5, "lam must be in"), ("impl", "sorted", "unknown retrieval impl")])
def test_bad_retrieval_config_is_refused(field, value, message):
    """Each would otherwise fail later: NaN probabilities (tau 0), an index error (k 0), no candidate at all."""
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(CFG, **{field: value})


def test_probabilities_match_float64_reference(rng, append, retrieve_fn):
    bank, instructions = random_setup(rng, append)
    for trial in range(5):
        instr = instructions[trial % len(instructions)] + 0.1 * rng.normal(size=DL).astype(np.float32)
        query = np.asarray(bank.keys[rng.integers(0, bank.capacity)]) + 0.3 * rng.normal(size=C).astype(np.float32)
        out = retrieve_fn(bank, query, instr, jax.random.key(trial), CFG)
        rows, probs = reference(bank, query, instr, CFG)
        assert bool(out.valid)
        np.testing.assert_array_equal(np.asarray(out.topk_rows)[: len(rows)], rows)
        np.testing.assert_allclose(np.asarray(out.topk_probs)[: len(rows)], probs, atol=1e-6)
        np.testing.assert_allclose(np.asarray(out.topk_probs).sum(), 1.0, atol=1e-6)
        assert int(out.row) in rows.tolist()
        assert int(out.successor) == int(bank.successor[int(out.row)]) >= 0


def test_sampled_frequencies_match_probabilities(rng, append, retrieve_fn):
    bank, instructions = random_setup(rng, append)
    instr = instructions[0]
    query = np.asarray(bank.keys[3])
    cfg = RetrievalConfig(k=5, temperature=0.5, top_n_rollouts=6, lam=0.8)  # a flat distribution: every row drawn
    draws = 20_000
    out = retrieve_fn(bank, np.tile(query, (draws, 1)), np.tile(instr, (draws, 1)), jax.random.key(7), cfg)
    rows, probs = reference(bank, query, instr, cfg)
    counts = np.array([(np.asarray(out.row) == r).sum() for r in rows])
    assert counts.sum() == draws  # nothing outside the shortlist
    chi2 = stats.chisquare(counts, draws * probs)
    assert chi2.pvalue > 1e-3, (counts, draws * probs)


def test_instruction_filter_excludes_other_instructions(rng, append, retrieve_fn):
    instructions = np.eye(4, DL, dtype=np.float32) + 0.01 * rng.normal(size=(4, DL)).astype(np.float32)
    bank = build_bank(rng, append, [SLOT] * 4, instructions)
    cfg = RetrievalConfig(k=5, top_n_rollouts=1)
    for task in range(4):
        # the query matches a row of ANOTHER task exactly, yet only the filtered task may be returned
        other = (task + 1) % 4
        out = retrieve_fn(bank, bank.keys[other * SLOT + 2], instructions[task], jax.random.key(task), cfg)
        assert np.all(np.asarray(out.topk_rows) // SLOT == task)
    off = retrieve_fn(bank, bank.keys[SLOT + 2], instructions[0], jax.random.key(0),
                      RetrievalConfig(k=5, use_instruction_filter=False), deterministic=True)
    assert int(off.row) == SLOT + 2


def test_efficiency_prior_favours_shorter_rollouts(rng, append, retrieve_fn):
    toks = rng.normal(size=(SLOT, L, C)).astype(np.float32)
    instr = rng.normal(size=(1, DL)).astype(np.float32)
    bank = build_bank(rng, append, [SLOT, 4], np.repeat(instr, 2, 0), tokens=[toks, toks])
    query = np.asarray(mean_max_key(toks[1]))
    out = retrieve_fn(bank, query, instr[0], jax.random.key(0), RetrievalConfig(k=2, top_n_rollouts=2, lam=0.5))
    long_row, short_row = 1, SLOT + 1  # identical keys, rollouts of length 10 and 4
    assert int(out.topk_rows[0]) == short_row and int(out.topk_rows[1]) == long_row
    assert float(out.topk_probs[0]) > float(out.topk_probs[1])
    flat = retrieve_fn(bank, query, instr[0], jax.random.key(0),
                       RetrievalConfig(k=2, top_n_rollouts=2, use_efficiency_prior=False))
    np.testing.assert_allclose(np.asarray(flat.topk_probs), 0.5, atol=1e-6)


def test_rows_without_successor_are_never_candidates(rng, append, retrieve_fn):
    bank, instructions = random_setup(rng, append)
    last_rows = np.flatnonzero(np.asarray(bank.valid) & (np.asarray(bank.successor) < 0))
    queries = np.asarray(bank.keys[last_rows])
    out = retrieve_fn(bank, queries, instructions[np.asarray(bank.rollout_task)[last_rows // SLOT]],
                      jax.random.key(1), CFG)
    finite = np.isfinite(np.asarray(out.topk_scores))
    assert not np.isin(np.asarray(out.topk_rows)[finite], last_rows).any()
    assert np.all(np.asarray(bank.successor)[np.asarray(out.row)] >= 0)


def test_empty_bank_is_invalid_and_finite(retrieve_fn):
    bank = bank_lib.create(SLOT * ROLLOUTS, (L, C), (TA, DA), DL, ROLLOUTS)
    out = retrieve_fn(bank, jnp.ones((3, C)), jnp.ones((3, DL)), jax.random.key(0), CFG)
    assert not np.any(np.asarray(out.valid))
    for leaf in (out.row, out.successor, out.prob, out.topk_probs):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(out.row) == 0) and np.all(np.asarray(out.topk_probs) == 0)


def test_deterministic_takes_the_best_row_and_batching_matches(rng, append, retrieve_fn):
    bank, instructions = random_setup(rng, append)
    queries = np.asarray(bank.keys[rng.integers(0, bank.capacity, size=(2, 3))])
    instr = instructions[rng.integers(0, len(instructions), size=(2, 3))]
    batched = retrieve_fn(bank, queries, instr, jax.random.key(0), CFG, deterministic=True)
    assert batched.row.shape == (2, 3) and batched.topk_rows.shape == (2, 3, CFG.k)
    np.testing.assert_array_equal(np.asarray(batched.row), np.asarray(batched.topk_rows[..., 0]))
    for i in range(2):
        for j in range(3):
            one = retrieve(bank, queries[i, j], instr[i, j], jax.random.key(0), CFG, deterministic=True)
            assert int(one.row) == int(batched.row[i, j])
            np.testing.assert_allclose(np.asarray(one.topk_probs), np.asarray(batched.topk_probs[i, j]), atol=1e-6)
    vmapped = jax.vmap(functools.partial(retrieve, config=CFG, deterministic=True), in_axes=(None, 0, 0, None))(
        bank, queries[0], instr[0], jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(vmapped.row), np.asarray(batched.row[0]))


def test_bad_shapes_raise_clear_errors(rng, append):
    bank, _ = random_setup(rng, append)
    with pytest.raises(ValueError, match="channels"):
        retrieve(bank, jnp.ones(C + 1), jnp.ones(DL), jax.random.key(0), CFG)
    with pytest.raises(ValueError, match="instruction"):
        retrieve(bank, jnp.ones(C), jnp.ones(DL + 2), jax.random.key(0), CFG)
    with pytest.raises(ValueError, match="batch"):
        retrieve(bank, jnp.ones((2, C)), jnp.ones((3, DL)), jax.random.key(0), CFG)


def test_instruction_ties_prefer_successful_then_shorter_rollouts(rng, append, retrieve_fn):
    instr = rng.normal(size=DL).astype(np.float32)
    bank = bank_lib.create(SLOT * ROLLOUTS, (L, C), (TA, DA), DL, ROLLOUTS)
    spec = [(9, False), (9, True), (4, True), (6, True), (3, False)]  # (length, success) in slots 0..4
    for n, ok in spec:
        toks = rng.normal(size=(SLOT, L, C)).astype(np.float32)
        bank = append(bank, toks, rng.normal(size=(SLOT, TA, DA)).astype(np.float32), instr, ok, 0, n)
    from efn_jax.retrieval.retrieval import instruction_filter

    mask = np.asarray(jax.jit(instruction_filter, static_argnums=2)(bank, instr, 2))
    assert np.flatnonzero(mask).tolist() == [2, 3]  # the two shortest successful rollouts, not slots 0 and 1


# ----------------------------------------------------------------------------- exact two-stage top-k
def ref_top_k(x, k):
    """NumPy reference of lax.top_k's order: float total order (-0.0 < +0.0), ties to the lower index."""
    bits = np.asarray(x, np.float32).view(np.int32)
    key = np.where(bits < 0, bits ^ 0x7FFFFFFF, bits).astype(np.int64)
    order = np.argsort(-key, axis=-1, kind="stable")[..., :k]
    return np.take_along_axis(np.asarray(x, np.float32), order, -1), order


def _topk_case(rng, kind, shape):
    if kind == "normal":
        return rng.normal(size=shape)
    if kind == "ties":
        return rng.integers(-3, 3, size=shape).astype(float)
    if kind == "sparse":  # fewer finite entries than k in some rows, -inf ties elsewhere
        x = rng.normal(size=shape)
        x[rng.random(shape) < 0.98] = -np.inf
        if len(shape) > 1:
            x[(0,) * (len(shape) - 1)] = -np.inf  # one row with no finite entry at all
        return x
    return rng.choice([0.0, -0.0, 1.0, -np.inf], size=shape)  # signed zeros and -inf only


# (shape, k, block, min_size, kind): blocks that do not divide N, k > finite entries, recursion over the
# block maxima (small min_size), unbatched and 3-d inputs, k blocks = all blocks, the automatic path
TOPK_CASES = [((5, 1000), 8, 16, 64, "normal"), ((3, 777), 10, 8, 64, "ties"), ((4, 500), 16, 7, 64, "sparse"),
              ((2, 300), 12, 5, 64, "zeros"), ((2, 5000), 4, 8, 64, "ties"), ((1234,), 5, 32, 64, "normal"),
              ((2, 3, 400), 6, 9, 64, "sparse"), ((2, 40), 5, 8, 64, "ties"), ((2, 20000), 8, None, 4096, "ties")]


@pytest.mark.parametrize("case", range(len(TOPK_CASES)))
def test_two_stage_top_k_equals_lax_top_k(case):
    shape, k, block, min_size, kind = TOPK_CASES[case]
    x = _topk_case(np.random.default_rng(case), kind, shape).astype(np.float32)
    fn = jax.jit(topk.top_k, static_argnums=(1, 2, 3))
    vals, idx = fn(x, k, block, min_size)
    ref_vals, ref_idx = ref_top_k(x, k)
    lax_vals, lax_idx = jax.lax.top_k(x, k)
    np.testing.assert_array_equal(np.asarray(idx), ref_idx)
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(lax_idx))
    np.testing.assert_array_equal(np.asarray(vals).view(np.int32), ref_vals.view(np.int32))  # -0.0 stays -0.0


@pytest.fixture(scope="module")
def impl_banks():
    """Banks of one shape: rollouts with identical tokens (exact score ties), a bank with fewer candidates
    than k (its shortlist ends in -inf rows), and an empty bank."""
    rng = np.random.default_rng(11)
    append = jax.jit(bank_lib.append_rollout)
    instructions = rng.normal(size=(4, DL)).astype(np.float32)
    shared = rng.normal(size=(SLOT, L, C)).astype(np.float32)
    lengths = [SLOT, 7, SLOT, 7, 4, 9, SLOT, 6]
    tokens = [shared if i % 2 == 0 else rng.normal(size=(SLOT, L, C)).astype(np.float32) for i in range(8)]
    near = instructions[np.arange(8) % 4] + 0.05 * rng.normal(size=(8, DL)).astype(np.float32)  # no filter ties
    ties = build_bank(rng, append, lengths, near, tokens)
    sparse = build_bank(rng, append, [2, 3], instructions[:2])
    empty = bank_lib.create(SLOT * ROLLOUTS, (L, C), (TA, DA), DL, ROLLOUTS)
    queries = np.array(ties.keys[rng.integers(0, 8 * SLOT, size=(2, 3))])
    queries[0, 0] = np.asarray(ties.keys[0])  # an exact duplicate of rows 0 and 20 (and 40, 60)
    return dict(ties=ties, sparse=sparse, empty=empty), queries, instructions[rng.integers(0, 4, size=(2, 3))]


IMPL_CONFIGS = [RetrievalConfig(k=5, top_n_rollouts=3, lam=0.8, top_k_block=7),
                RetrievalConfig(k=8, use_instruction_filter=False, use_efficiency_prior=False, top_k_block=4),
                RetrievalConfig(k=5, top_n_rollouts=3, lam=0.8, ref_length=5.0, top_k_block=7)]


# the first config by default; the other two (each compiles every impl again) under -m slow
@pytest.mark.parametrize("cfg", [IMPL_CONFIGS[0]] + [pytest.param(c, marks=pytest.mark.slow) for c in IMPL_CONFIGS[1:]],
                         ids=["filter+prior", "plain-cosine", "fixed-ref-length"])
def test_every_impl_returns_the_rows_of_lax_top_k(impl_banks, retrieve_fn, cfg):
    banks, queries, instr = impl_banks
    impls = [i for i in IMPLS if i != "pallas" or jax.default_backend() == "gpu"]  # off a GPU it is two_stage
    outs = {impl: {name: retrieve_fn(b, queries, instr, jax.random.key(3), dataclasses.replace(cfg, impl=impl))
                   for name, b in banks.items()} for impl in impls}
    assert set(impls) >= {"plain", "vmap", "two_stage", "pallas_interpret"}
    for name, bank in banks.items():
        ref = outs["plain"][name]
        for impl in impls:
            out = outs[impl][name]
            np.testing.assert_array_equal(np.asarray(out.topk_rows), np.asarray(ref.topk_rows), err_msg=impl)
            for field in ("row", "successor", "valid"):
                np.testing.assert_array_equal(np.asarray(getattr(out, field)), np.asarray(getattr(ref, field)))
            np.testing.assert_allclose(np.asarray(out.topk_probs), np.asarray(ref.topk_probs), atol=1e-6)
        for i in range(2):
            for j in range(3):
                rows, probs = reference(bank, queries[i, j], instr[i, j], cfg)
                got = np.asarray(ref.topk_rows[i, j])
                np.testing.assert_array_equal(got[: len(rows)], rows)
                np.testing.assert_allclose(np.asarray(ref.topk_probs[i, j])[: len(rows)], probs, atol=1e-6)
                # past the candidates, lax.top_k's -inf entries: the lowest rows that are no candidate
                none = np.flatnonzero(np.isneginf(reference_scores(bank, queries[i, j], instr[i, j], cfg)))
                np.testing.assert_array_equal(got[len(rows):], none[: cfg.k - len(rows)])
                assert np.all(np.isneginf(np.asarray(ref.topk_scores[i, j])[len(rows):]))
    # duplicated keys tie exactly; the lower row comes first (cfg 2 has no filter and no prior)
    if not cfg.use_efficiency_prior:
        assert np.asarray(outs["two_stage"]["ties"].topk_rows[0, 0])[:4].tolist() == [0, 20, 40, 60]


@pytest.mark.parametrize("persistent", [None, 3])
def test_score_kernel_block_maxima_match_the_xla_scores(persistent):
    """Kernel (interpret mode) block maxima of s = 0.9 q.k + bias[q, slot] + row_bias over 1000 rows (not a
    multiple of the 128-row tile), 24 channels (not a power of two), some rollouts and rows filtered out."""
    from efn_jax.retrieval import kernels

    rng = np.random.default_rng(5)
    q, n, d, slot = 3, 1000, 24, 10
    qv, keys = (rng.normal(size=s).astype(np.float32) for s in ((q, d), (n, d)))
    bias = np.where(rng.random((q, n // slot)) < 0.5, -np.inf, rng.random((q, n // slot))).astype(np.float32)
    row_bias = np.where(rng.random(n) < 0.2, -np.inf, 0.0).astype(np.float32)
    got = kernels.score_block_maxima(qv, keys, bias, row_bias, slot_len=slot, scale=0.9, sub=16,
                                     persistent=persistent, interpret=True)
    scores = 0.9 * (qv.astype(np.float64) @ keys.T.astype(np.float64)) + np.repeat(bias, slot, 1) + row_bias
    padded = np.concatenate([scores, np.full((q, 1008 - n), -np.inf)], axis=1)
    ref = padded.reshape(q, 63, 16).max(-1)
    assert got.shape == ref.shape
    np.testing.assert_array_equal(np.isfinite(np.asarray(got)), np.isfinite(ref))
    np.testing.assert_allclose(np.where(np.isfinite(ref), np.asarray(got), 0), np.where(np.isfinite(ref), ref, 0),
                               atol=1e-5)


def lowers_for_cuda(fn, *shapes):
    """True when ``fn`` lowers for CUDA with its Pallas kernels compiled to Triton IR (no GPU needed)."""
    from jax import export

    checks = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    exported = export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=checks)(*shapes)
    return "xla.gpu.triton" in exported.mlir_module()


@pytest.mark.parametrize("q, d, persistent", [(256, 256, None), (1, 4096, None), (256, 256, 132)])
def test_score_kernel_lowers_to_triton_at_the_benchmark_shapes(q, d, persistent):
    from efn_jax.retrieval import kernels

    n, slot = 1_000_000, 100
    fn = functools.partial(kernels.score_block_maxima, slot_len=slot, scale=0.9, persistent=persistent)
    shape = jax.ShapeDtypeStruct
    assert lowers_for_cuda(fn, shape((q, d), jnp.bfloat16), shape((n, d), jnp.bfloat16),
                           shape((q, n // slot), jnp.float32), shape((n,), jnp.float32))
