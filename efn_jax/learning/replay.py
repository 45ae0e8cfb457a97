"""The on-device replay buffer: brax's uniform-sampling queue, written as a ring once it is full.

brax's ``UniformSamplingQueue`` keeps its rows in insertion order: once full, every insert first rolls the whole
buffer by the batch size (a copy of all of it; 2.7 GB for EFN's default rows), then writes at the end.
``RingReplay`` writes the batch over the oldest rows in place instead. It holds the same rows (the last
``capacity`` inserted) and samples them uniformly, so it is the same replay in distribution; only where a row
sits differs. Before the buffer first fills, both hold every row at the same place and sample the same rows for
the same key.

The state is brax's ``ReplayBufferState`` with its two counters read as: ``insert_position`` = rows held (as in
brax while filling), ``sample_position`` = 0 while filling, then the ring's write cursor (the oldest row). A state
brax wrote (``sample_position`` 0, rows in insertion order) therefore continues correctly here: not full, it
writes after the last row; full, the cursor 0 is its oldest row.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.training import replay_buffers


class RingReplay(replay_buffers.UniformSamplingQueue):
    """``UniformSamplingQueue`` whose full inserts overwrite the oldest rows in place (module docstring)."""

    def _check_shape(self, buffer_state: replay_buffers.ReplayBufferState):
        if buffer_state.data.shape != self._data_shape:
            raise ValueError(f"replay data shape {buffer_state.data.shape} does not match the buffer's "
                             f"{self._data_shape}")

    def insert_internal(self, buffer_state: replay_buffers.ReplayBufferState, samples):
        self._check_shape(buffer_state)
        update = self._flatten_fn(samples)
        capacity, n = self._data_shape[0], update.shape[0]
        held = buffer_state.insert_position
        cursor = jnp.where(held < capacity, held, buffer_state.sample_position)
        rows = (cursor + jnp.arange(n, dtype=cursor.dtype)) % capacity
        data = buffer_state.data.at[rows].set(update, unique_indices=True, mode="promise_in_bounds")
        held_after = jnp.minimum(held + n, capacity)
        cursor_after = jnp.where(held_after < capacity, 0, (cursor + n) % capacity).astype(cursor.dtype)
        return buffer_state.replace(data=data, insert_position=held_after.astype(held.dtype),
                                    sample_position=cursor_after)

    def sample_internal(self, buffer_state: replay_buffers.ReplayBufferState):
        self._check_shape(buffer_state)
        key, sample_key = jax.random.split(buffer_state.key)
        idx = jax.random.randint(sample_key, (self._sample_batch_size,), minval=0,
                                 maxval=buffer_state.insert_position)
        batch = jnp.take(buffer_state.data, idx, axis=0, mode="wrap")
        return buffer_state.replace(key=key), self._unflatten_fn(batch)

    def size(self, buffer_state: replay_buffers.ReplayBufferState):
        return buffer_state.insert_position
