"""RingReplay against a NumPy reference of "the last `capacity` rows inserted" and against brax's queue."""
import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training import replay_buffers

from efn_jax.learning.replay import RingReplay

CAPACITY, BATCH, SAMPLE = 10, 4, 64
DUMMY = {"id": jnp.zeros(()), "x": jnp.zeros((3,))}


def rows(start):
    ids = np.arange(start, start + BATCH, dtype=np.float32)
    return {"id": jnp.asarray(ids), "x": jnp.asarray(np.stack([ids, -ids, 2 * ids], 1))}


@pytest.fixture(scope="module")
def ring():
    buffer = RingReplay(CAPACITY, DUMMY, SAMPLE)
    return buffer, jax.jit(buffer.insert), jax.jit(buffer.sample)


def held_rows(buffer, state):
    """(ids of the rows held, each row's x consistent with its id)."""
    flat = np.asarray(state.data)[: int(buffer.size(state))]
    tree = buffer._unflatten_fn(jnp.asarray(flat))
    ids = np.asarray(tree["id"])
    np.testing.assert_array_equal(np.asarray(tree["x"]), np.stack([ids, -ids, 2 * ids], 1))
    return ids


def test_holds_the_last_capacity_rows_inserted(ring):
    buffer, insert, sample = ring
    state = buffer.init(jax.random.key(0))
    reference = collections.deque(maxlen=CAPACITY)
    for i in range(7):  # 28 rows through a buffer of 10: wraps at rows that are no multiple of the batch
        state = insert(state, rows(BATCH * i))
        reference.extend(range(BATCH * i, BATCH * (i + 1)))
        assert int(buffer.size(state)) == len(reference)
        assert sorted(held_rows(buffer, state)) == sorted(reference)
        state, batch = sample(state)
        assert set(np.asarray(batch["id"]).tolist()) <= set(reference)


def test_samples_every_held_row_uniformly(ring):
    buffer, insert, sample = ring
    state = buffer.init(jax.random.key(1))
    for i in range(5):
        state = insert(state, rows(BATCH * i))
    counts = collections.Counter()
    for _ in range(200):
        state, batch = sample(state)
        counts.update(np.asarray(batch["id"]).astype(int).tolist())
    assert set(counts) == set(range(10, 20))
    # 12,800 draws over 10 rows: each count ~ Binomial(12800, 0.1), sd 34; 6 sd either side
    assert all(abs(c - 1280) < 6 * 34 for c in counts.values()), counts


def test_matches_brax_before_full_and_continues_a_brax_state(ring):
    buffer, insert, sample = ring
    brax_queue = replay_buffers.UniformSamplingQueue(CAPACITY, DUMMY, SAMPLE)
    ours, theirs = buffer.init(jax.random.key(2)), brax_queue.init(jax.random.key(2))
    for i in range(2):  # 8 of 10 rows: nothing dropped yet, the same layout and the same samples
        ours, theirs = insert(ours, rows(BATCH * i)), jax.jit(brax_queue.insert)(theirs, rows(BATCH * i))
        for field in ("data", "insert_position", "sample_position"):
            np.testing.assert_array_equal(np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field)))
        (_, mine), (_, brax_batch) = sample(ours), jax.jit(brax_queue.sample)(theirs)
        np.testing.assert_array_equal(np.asarray(mine["id"]), np.asarray(brax_batch["id"]))
    for i in range(2, 5):  # brax fills and rolls; its full state then goes on as a ring
        theirs = jax.jit(brax_queue.insert)(theirs, rows(BATCH * i))
    state = insert(theirs, rows(BATCH * 5))
    assert sorted(held_rows(buffer, state)) == list(range(14, 24))


def test_a_full_insert_writes_in_place(ring):
    """No roll, no cond, no copy of the buffer: one scatter of the batch's rows."""
    buffer, _, _ = ring
    state = buffer.init(jax.random.key(3))
    eqns = jax.make_jaxpr(buffer.insert)(state, rows(0)).jaxpr.eqns
    assert not {e.primitive.name for e in eqns} & {"cond", "while"}
    whole = [e.primitive.name for e in eqns for v in e.outvars if v.aval.shape == state.data.shape]
    assert whole == ["scatter"]


def test_an_insert_larger_than_the_capacity_is_refused(ring):
    """More rows than the ring holds would write some rows twice in one scatter: brax's check, which the ring
    keeps, refuses it before anything is written."""
    buffer, insert, _ = ring
    too_many = {"id": jnp.zeros(CAPACITY + 1), "x": jnp.zeros((CAPACITY + 1, 3))}
    with pytest.raises(ValueError, match="larger than the maximum replay size"):
        insert(buffer.init(jax.random.key(0)), too_many)
