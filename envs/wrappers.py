"""Auto-reset with a FRESH key per episode, keeping the finished episode's outcome visible.

brax's own `AutoResetWrapper` caches the first state of the env and, when an episode ends, restores
that very state: every episode of a given env would then replay the same layout, task and noise.
`FreshAutoResetWrapper` instead resets a finished env with a new key drawn from a per-env key chain
stored in ``info['reset_rng']``, so every episode gets a fresh layout.

On the step where an episode ends, the returned state is already the first state of the next
episode (``obs``, ``pipeline_state``, ``info``), while ``reward`` and ``done`` are those of the
finished step and the finished episode's outcome is kept in ``info['last_success']``,
``info['last_steps']``, ``info['last_task_id']`` and ``info['episode_done']`` (True only on that
step); these persist until the next episode ends. ``info['obs_before_reset']`` is not kept (it would
double the state); a training loop that needs the terminal observation should step the inner env.

It works on a batched env (e.g. `VmapWrapper`, keys [N]) or an unbatched one (a single key).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

_KEY = "reset_rng"
_BOOK = ("last_success", "last_steps", "last_task_id", "episode_done")


def _where_done(done, new, old):
    """Per-env select: `new` where done, else `old` (done broadcast over trailing dims). The MJX data goes through
    ``mjx.Data.where``, per env: with the Warp backend some of its arrays are shared by all envs."""
    def pick(n, o):
        d = jnp.reshape(done, done.shape + (1,) * (n.ndim - done.ndim))
        return jnp.where(d, n, o)
    merge = lambda d, n, o: o.where(d, n)
    data = merge(done, new.pipeline_state, old.pipeline_state) if done.ndim == 0 else jax.vmap(merge)(
        done, new.pipeline_state, old.pipeline_state)
    rest = jax.tree.map(pick, new.replace(pipeline_state=None), old.replace(pipeline_state=None))
    return rest.replace(pipeline_state=data)


def _split_chain(keys):
    """Splits each key of a (possibly batched) key array into (next chain key, episode key)."""
    if keys.ndim == (0 if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key) else 1):
        k = jax.random.split(keys)
        return k[0], k[1]
    k = jax.vmap(jax.random.split)(keys)
    return k[:, 0], k[:, 1]


class FreshAutoResetWrapper(Wrapper):
    """Resets finished episodes with fresh keys; records the finished episode's success and length."""

    def __init__(self, env: Env, num_envs: int | None = None):
        """`num_envs`: if given, `reset` accepts a single key and splits it into that many."""
        super().__init__(env)
        self.num_envs = num_envs

    def reset(self, rng: jax.Array) -> State:
        if self.num_envs is not None:
            rng = jax.random.split(rng, self.num_envs)
        chain, episode = _split_chain(rng)
        state = self.env.reset(episode)
        info = dict(state.info)
        info[_KEY] = chain
        info["last_success"] = jnp.zeros_like(info["success"])
        info["last_steps"] = jnp.zeros_like(info["steps"])
        info["last_task_id"] = info["task_id"]
        info["episode_done"] = jnp.zeros_like(info["success"])
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        return self.after_step(state, self.env.step(self.strip(state), action))

    @staticmethod
    def strip(state: State) -> State:
        """The inner env's view of a wrapped state (the bookkeeping entries removed from info)."""
        return state.replace(info={k: v for k, v in state.info.items() if k not in (_KEY,) + _BOOK})

    def after_step(self, state: State, nstate: State) -> State:
        """Given the wrapped state before a step and the inner env's next state, resets the envs
        that are done with fresh keys and updates the bookkeeping (``step`` = strip, step, this)."""
        done = nstate.done > 0.5
        chain, episode = _split_chain(state.info[_KEY])
        fresh = self.env.reset(episode)
        merged = _where_done(done, fresh, nstate)
        info = dict(merged.info)
        info[_KEY] = chain
        info["last_success"] = jnp.where(done, nstate.info["success"], state.info["last_success"])
        info["last_steps"] = jnp.where(done, nstate.info["steps"], state.info["last_steps"])
        info["last_task_id"] = jnp.where(done, nstate.info["task_id"], state.info["last_task_id"])
        info["episode_done"] = done
        # reward, done and metrics describe the finished step, not the fresh state
        return merged.replace(info=info, metrics=dict(nstate.metrics), reward=nstate.reward, done=nstate.done)
