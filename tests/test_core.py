"""Key fusion, token cosine matrix, Sinkhorn similarity and the shaped reward against float64 NumPy
references and their invariants (paper Eq. 1-2, App. B.2, Eq. 13)."""
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from efn_jax import RewardConfig, mean_max_key, shaped_reward, sinkhorn_plan, sinkhorn_similarity, token_cosine_matrix
from efn_jax.memory.keys import entity_key

from references import ref_entity_key, ref_mean_max_key, ref_normalize, ref_reward, ref_sinkhorn


@pytest.fixture
def rng(request):
    # fresh inputs per test, reproducible from the test's name
    return np.random.default_rng(zlib.crc32(request.node.name.encode()))


# ----------------------------------------------------------------------------- keys
def test_mean_max_key_matches_float64_reference(rng):
    f = rng.normal(size=(3, 5, 12, 32)).astype(np.float32)
    k = mean_max_key(f)
    assert k.shape == (3, 5, 32) and k.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(k), ref_mean_max_key(f), atol=2e-6)


def test_mean_max_key_is_unit_norm_and_token_order_invariant(rng):
    f = rng.normal(size=(7, 16, 64)).astype(np.float32) * rng.uniform(0.1, 10, size=(7, 16, 1))
    k = np.asarray(mean_max_key(f))
    np.testing.assert_allclose(np.linalg.norm(k, axis=-1), 1.0, atol=1e-5)
    perm = rng.permutation(16)
    np.testing.assert_allclose(np.asarray(mean_max_key(f[:, perm])), k, atol=1e-6)


def test_entity_key_matches_float64_reference_and_keeps_token_order(rng):
    f = rng.normal(size=(3, 6, 8)).astype(np.float32) * rng.uniform(0.1, 10, size=(3, 6, 1))
    k = np.asarray(entity_key(f))
    assert k.shape == (3, 48)
    np.testing.assert_allclose(k, ref_entity_key(f), atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(k, axis=-1), 1.0, atol=1e-5)
    swapped = np.asarray(entity_key(f[:, [1, 0, 2, 3, 4, 5]]))  # the same entities in other places: another key
    assert np.all(np.sum(k * swapped, axis=-1) < 1 - 1e-3)


def test_mean_max_key_under_jit_and_vmap(rng):
    f = rng.normal(size=(4, 8, 16)).astype(np.float32)
    np.testing.assert_allclose(jax.jit(jax.vmap(mean_max_key))(f), mean_max_key(f), atol=1e-6)


def test_token_cosine_matrix_matches_reference(rng):
    x = rng.normal(size=(2, 6, 24)).astype(np.float32)
    y = rng.normal(size=(2, 9, 24)).astype(np.float32)
    s = token_cosine_matrix(x, y)
    assert s.shape == (2, 6, 9)
    ref = np.einsum("bic,bjc->bij", ref_normalize(x.astype(np.float64)), ref_normalize(y.astype(np.float64)))
    np.testing.assert_allclose(np.asarray(s), ref, atol=1e-6)
    assert np.all(np.abs(np.asarray(s)) <= 1 + 1e-6)


# ----------------------------------------------------------------------------- Sinkhorn similarity
def test_sinkhorn_matches_float64_reference(rng):
    x = rng.normal(size=(12, 32)).astype(np.float32)
    y = (x + 0.7 * rng.normal(size=(12, 32))).astype(np.float32)[rng.permutation(12)]
    ref_plan, ref_sim = ref_sinkhorn(x, y)
    np.testing.assert_allclose(np.asarray(sinkhorn_plan(x, y)), ref_plan, atol=1e-5)
    assert abs(float(sinkhorn_similarity(x, y)) - ref_sim) < 1e-5


def test_sinkhorn_plan_has_uniform_marginals(rng):
    x = rng.normal(size=(5, 16, 32)).astype(np.float32)
    y = rng.normal(size=(5, 20, 32)).astype(np.float32)
    p = np.asarray(sinkhorn_plan(x, y, n_iter=200))
    assert p.shape == (5, 16, 20) and np.all(p >= 0)
    np.testing.assert_allclose(p.sum(-1), 1 / 16, atol=1e-4)
    np.testing.assert_allclose(p.sum(-2), 1 / 20, atol=1e-6)
    np.testing.assert_allclose(p.sum((-2, -1)), 1.0, atol=1e-5)


def test_similarity_range_and_ordering(rng):
    x = rng.normal(size=(8, 16, 32)).astype(np.float32)
    near = (x + 0.3 * rng.normal(size=x.shape)).astype(np.float32)
    unrelated = rng.normal(size=x.shape).astype(np.float32)
    s_self, s_near, s_far = (np.asarray(sinkhorn_similarity(x, y)) for y in (x, near, unrelated))
    for s in (s_self, s_near, s_far):
        assert np.all((s >= 0) & (s <= 1))
    assert np.all(s_self > s_near) and np.all(s_near > s_far)
    np.testing.assert_allclose(s_self, 1.0, atol=1e-4)


def test_similarity_batched_equals_loop_and_jit(rng):
    x = rng.normal(size=(3, 4, 8, 16)).astype(np.float32)
    y = rng.normal(size=(3, 4, 8, 16)).astype(np.float32)
    batched = np.asarray(jax.jit(sinkhorn_similarity)(x, y))
    loop = np.array([[float(sinkhorn_similarity(x[i, j], y[i, j])) for j in range(4)] for i in range(3)])
    np.testing.assert_allclose(batched, loop, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(sinkhorn_similarity)(x, y)), loop, atol=1e-6)


@pytest.mark.slow  # the peer check (ott-jax's solver compiles on its own); the float64 references run by default
def test_similarity_agrees_with_ott_jax(rng):
    pytest.importorskip("ott")
    from ott.geometry import costs, pointcloud
    from ott.problems.linear import linear_problem
    from ott.solvers.linear import sinkhorn

    solver = sinkhorn.Sinkhorn(min_iterations=500, max_iterations=500, threshold=-1.0, inner_iterations=1)
    for _ in range(3):
        x = rng.normal(size=(16, 32)).astype(np.float32)
        y = (x + rng.uniform(0.2, 2.0) * rng.normal(size=(16, 32))).astype(np.float32)
        geom = pointcloud.PointCloud(jnp.asarray(x), jnp.asarray(y), cost_fn=costs.Cosine(), epsilon=0.05)
        plan = solver(linear_problem.LinearProblem(geom)).matrix
        ott_sim = 0.5 * (float(jnp.sum(plan * token_cosine_matrix(x, y))) + 1)
        assert abs(float(sinkhorn_similarity(x, y)) - ott_sim) < 1e-3


def _adversarial_pairs(rng):
    """Equal-size pairs (16 x 32 tokens): identical, orthogonal, random, near-duplicate, opposite, zero tokens;
    unequal pairs (12 vs 20 tokens): random and one token set repeated."""
    x = rng.normal(size=(16, 32))
    eye = np.eye(32)
    same = [(x, x), (eye[:16], eye[16:]), (rng.normal(size=(16, 32)), rng.normal(size=(16, 32))),
            (x, x + 1e-3 * rng.normal(size=x.shape)), (x, -x), (np.zeros((16, 32)), x)]
    z = rng.normal(size=(12, 32))
    unequal = [(z, rng.normal(size=(20, 32))), (z, np.concatenate([z, z[:8]]))]
    stack = lambda pairs: tuple(np.stack([p[i] for p in pairs]).astype(np.float32) for i in (0, 1))
    return [stack(same), stack(unequal)]


@pytest.mark.parametrize("method", ["log", "exp", "pallas_interpret"])
def test_every_sinkhorn_method_matches_float64_on_adversarial_inputs(rng, method):
    sim = jax.jit(lambda a, b: sinkhorn_similarity(a, b, method=method))
    plan = jax.jit(lambda a, b: sinkhorn_plan(a, b, method=method))
    for x, y in _adversarial_pairs(rng):
        got_sim, got_plan = np.asarray(sim(x, y)), np.asarray(plan(x, y))
        assert np.all(np.isfinite(got_sim)) and np.all(np.isfinite(got_plan))
        for i in range(len(x)):
            ref_plan, ref_sim = ref_sinkhorn(x[i], y[i])
            np.testing.assert_allclose(got_plan[i], ref_plan, atol=1e-5, err_msg=f"{method} pair {i}")
            assert abs(float(got_sim[i]) - ref_sim) < 1e-5, (method, i, float(got_sim[i]), ref_sim)


def test_exp_method_falls_back_to_log_domain_for_small_eps(rng):
    x = (np.eye(16)[0] + 0.1 * rng.normal(size=(8, 16))).astype(np.float32)
    y = rng.normal(size=(8, 16)).astype(np.float32)
    y[0] = -np.eye(16)[0]  # cos ~ -1 to every x token: e^(-2/0.01) underflows, the exp form would divide by 0
    _, ref_sim = ref_sinkhorn(x, y, eps_ot=0.01)
    sim = jax.jit(sinkhorn_similarity, static_argnames=("eps_ot", "method"))
    assert abs(float(sim(x, y, eps_ot=0.01, method="exp")) - ref_sim) < 1e-5
    with pytest.raises(ValueError, match="method"):
        sinkhorn_similarity(x, y, method="fast")


def test_sinkhorn_kernel_streaming_and_resident_blocks_match_float64(rng):
    """A pair too large for one block of the iteration kernel (130 x 70 tokens: two row blocks), with none or
    one block kept on chip and one pair per launch, and the same on K rounded to bfloat16 (packed in pairs;
    all, none or one block on chip): the same similarity as the float64 reference."""
    from efn_jax.retrieval import kernels

    x = rng.normal(size=(2, 130, 48)).astype(np.float32)
    y = (x[:, :70] + 0.5 * rng.normal(size=(2, 70, 48))).astype(np.float32)
    ref = [ref_sinkhorn(x[i], y[i])[1] for i in range(2)]
    for kw in (dict(resident=0), dict(resident=1, pair_chunk=1), dict(bf16=True), dict(bf16=True, resident=0),
               dict(bf16=True, resident=1, pair_chunk=1)):
        fn = jax.jit(lambda a, b: kernels.sinkhorn_score(a, b, 0.05, 50, interpret=True, **kw))
        got = 0.5 * (np.clip(np.asarray(fn(x, y)), -1, 1) + 1)
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=str(kw))


def test_sinkhorn_bf16_kernel_keeps_a_256_token_pair_on_chip(rng):
    """The benchmark's pair size (256 x 256 tokens: four row blocks, all held packed through the iterations)."""
    from efn_jax.retrieval import kernels

    x = rng.normal(size=(1, 256, 32)).astype(np.float32)
    y = (x + 0.7 * rng.normal(size=x.shape)).astype(np.float32)
    fn = jax.jit(lambda a, b: kernels.sinkhorn_score(a, b, 0.05, 50, interpret=True, bf16=True))
    got = 0.5 * (np.clip(np.asarray(fn(x, y)), -1, 1) + 1)
    assert abs(float(got[0]) - ref_sinkhorn(x[0], y[0])[1]) < 1e-5


def test_bf16_packing_rounds_to_nearest_even_and_unpacks_exactly(rng):
    """The bfloat16 pairs of the Sinkhorn kernel: rounding equals ml_dtypes' (ties to even, including exact ties
    and values that round up to the next binade), and unpacking returns both halves exactly."""
    import ml_dtypes

    from efn_jax.retrieval import kernels

    x = np.concatenate([rng.uniform(0, 1, 4000), np.exp(rng.uniform(-80, 0, 4000)), [0.0, 1.0]]).astype(np.float32)
    bits = x.view(np.uint32)
    ties = ((bits & 0xFFFF0000) | 0x8000).view(np.float32)  # exactly halfway between two bfloat16 values
    top = ((bits | 0xFFFF) & ~np.uint32(0x8000)).view(np.float32)  # just below halfway
    x = np.concatenate([x, ties, top, [1.0 - 2.0 ** -9, 1.0 - 2.0 ** -10]]).astype(np.float32).reshape(2, -1)
    lo, hi = jax.jit(lambda a, b: kernels._unpack_bf16(kernels._pack_bf16(a, b)))(x[0], x[1])
    for got, want in zip((lo, hi), x):
        np.testing.assert_array_equal(np.asarray(got), want.astype(ml_dtypes.bfloat16).astype(np.float32))


@pytest.mark.parametrize("pairs, length, channels, bf16", [(256, 256, 4096, False), (256, 256, 4096, True),
                                                            (256, 16, 64, False), (3, 12, 20, False)])
def test_sinkhorn_kernels_lower_to_triton(pairs, length, channels, bf16):
    """The Pallas path lowers for CUDA (Triton IR) at the benchmark shapes, without a GPU."""
    from jax import export

    from efn_jax.retrieval import kernels

    checks = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    shape = jax.ShapeDtypeStruct((pairs, length, channels), jnp.float32)
    fn = jax.jit(lambda x, y: kernels.sinkhorn_score(x, y, 0.05, 50, bf16=bf16))
    exported = export.export(fn, platforms=["cuda"], disabled_checks=checks)(shape, shape)
    assert exported.mlir_module().count("xla.gpu.triton") == 2  # the kernel matrix and the iterations


def test_sinkhorn_rejects_zero_iterations():
    with pytest.raises(ValueError, match="n_iter"):
        sinkhorn_plan(np.ones((2, 3)), np.ones((2, 3)), n_iter=0)


# ----------------------------------------------------------------------------- shaped reward (Eq. 13)
def test_reward_hand_computed_cases():
    c = RewardConfig()
    # progress: s_next 0.8, s_cur 0.7, s_stay 0.9 -> 0.1*0.8 + 20*0.1 + 0.3*0.1 - 0 - 0.01 = 2.1 -> clipped 1
    r, t = shaped_reward(0.8, 0.7, 0.9)
    assert float(r) == 1.0 and abs(float(t.unclipped) - 2.1) < 1e-5
    # idle: p = 0 -> n = eps; r = 0.08 + 0 + 0.03 - 20*0.8*0.005*0.9 - 0.01 = 0.028
    r, t = shaped_reward(0.8, 0.8, 0.9)
    assert abs(float(r) - 0.028) < 1e-6
    assert abs(float(t.lazy) + 0.072) < 1e-6 and abs(float(t.progress)) < 1e-9
    # regress: p = -0.1 -> n = 0.105; lazy = -20*0.5*0.105*0.99 = -1.0395
    r, t = shaped_reward(0.5, 0.6, 0.99)
    assert abs(float(t.unclipped) - (0.05 + 0.003 - 1.0395 - 0.01)) < 1e-5
    assert abs(float(r) - (0.05 + 0.003 - 1.0395 - 0.01)) < 1e-5
    assert abs(float(t.time) + c.lam_time) < 1e-9


def test_reward_matches_reference_on_random_inputs(rng):
    s = rng.uniform(0, 1, size=(3, 200)).astype(np.float32)
    s[1] = np.clip(s[0] - rng.normal(0, 0.01, 200), 0, 1)  # include near-idle cases around eps
    r, terms = shaped_reward(s[0], s[1], s[2])
    ref = np.array([ref_reward(*map(float, col)) for col in s.T])
    np.testing.assert_allclose(np.asarray(r), ref, atol=1e-5)
    summed = sum(np.asarray(getattr(terms, f)) for f in ("absolute", "progress", "motion", "lazy", "time", "residual"))
    np.testing.assert_allclose(summed, np.asarray(terms.unclipped), atol=1e-6)
    assert np.all(np.abs(np.asarray(r)) <= 1)


def test_reward_residual_penalty(rng):
    res = rng.normal(size=(5, 4, 16)).astype(np.float32)
    c = RewardConfig(lam_res=0.01)
    _, terms = shaped_reward(np.full(5, 0.5), np.full(5, 0.5), np.full(5, 0.5), c, residual=res)
    np.testing.assert_allclose(np.asarray(terms.residual), -0.01 * (res.astype(np.float64) ** 2).sum((1, 2)), rtol=1e-5)
