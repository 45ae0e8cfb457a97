"""The vectorized residual-SAC loop (Algorithm B.1) over batched envs, fully on device.

One jitted ``epoch`` is a ``lax.scan`` over actor steps. Each actor step: the frozen base policy's latent
action a0_t for every env -> the retrieval for the current frame (computed at the end of the previous step)
-> residual Delta a_t ~ pi(. | c_t) -> env step with decode(a0_t + Delta a_t) -> a0_{t+1} and the retrieval for
the new frame -> the three Sinkhorn similarities against the retrieved row and its successor -> the shaped
reward (Eq. 13) -> replay insert. Beside it, ``updates_per_step`` SAC gradient steps on batches from the replay
as it stood before this actor step: both read the same parameters, so neither waits for the other. Algorithm
B.1 runs them after the insert; here the new transitions become samplable one actor step later.

The library does not import ``envs``: ``env`` is any brax-style batched env with auto-reset whose ``obs`` are
the frozen tokens [E, L, C] and whose ``info`` holds ``task_id``, ``last_success``, ``last_steps``;
``policy`` is the frozen base policy (``efn_jax.interface.BasePolicy``).

The baselines of App. B.4 (``config.method.learner``) run the same loop with their own contexts (``efn_jax.learners``):
ResAct reads the previous frame and action, R2A recomputes its retrieval context u_t over the bank (its ``Memory``,
built once per epoch) for every sampled transition at t and t+1 with the current parameters, GC-TTT pre-trains
its goal-conditioned residual. They train on the reward ``method.reward_source`` names (``train.py --method``: the
env's).

Data-parallel groups (``efn_jax.running.parallel``) run these same methods once per group under ``vmap`` inside
``shard_map``: with ``axis_name`` set, the gradients, the reward statistics, the update gate and the epoch
metrics are reduced over all groups; with ``bank_axis`` set, the bank is row-sharded over that mesh axis. With
neither (the default, one group) nothing here changes.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
from brax.training import replay_buffers
from flax import struct

from efn_jax import learners
from efn_jax.config import EFNConfig
from efn_jax.learning import residual as residual_lib
from efn_jax.learning import reward as reward_lib
from efn_jax.learning import sac
from efn_jax.learning.act import row_tokens
from efn_jax.learning.networks import reads_instruction
from efn_jax.learning.replay import RingReplay
from efn_jax.learning.sharding import take_rows
from efn_jax.memory import growth
from efn_jax.memory.bank import ExperienceBank
from efn_jax.memory.keys import mean_max_key
from efn_jax.retrieval.retrieval import Retrieved, retrieve, retrieve_sharded

EXPLORATION_NOISE = 0.1  # w/o-SAC ablation: Gaussian noise (x residual_scale) on the deterministic residual


def _where(pred, on_true, on_false):
    """``on_true`` where the scalar ``pred`` holds, else ``on_false``, leaf by leaf. For cheap branches in place of
    ``lax.cond``: an unbatched cond makes XLA's GPU runtime copy the predicate to the host and wait for the GPU."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _site(env_state):
    """[E] int32: each env's deployment site (0 for an env without sites)."""
    return env_state.info.get("site", jnp.zeros_like(env_state.info["task_id"])).astype(jnp.int32)


def retrieval_logs(bank, retrieved: Retrieved, task_id) -> dict:
    """Over the envs whose retrieval found a row: the share whose row belongs to a rollout of the env's own task,
    and the mean probability the drawn row had (1 under argmax selection only where the shortlist is one row)."""
    ok = retrieved.valid.astype(jnp.float32)
    same = (bank.rollout_task[bank.row_slot(retrieved.row)] == task_id).astype(jnp.float32)
    n = jnp.maximum(jnp.sum(ok), 1.0)
    return dict(retrieval_same_task=jnp.sum(ok * same) / n, retrieval_prob=jnp.sum(ok * retrieved.prob) / n)


def teacher_for(config: EFNConfig, spec):
    """The teacher a ``Trainer`` of ``config`` distils: the spec's demonstrator where ``sac.teacher_weight`` > 0
    (None where the weight is 0, or where the spec has none: the Trainer then refuses the weight)."""
    return spec.demonstrator if config.sac.teacher_weight > 0 else None


@struct.dataclass
class EnvCarry:
    env_state: Any  # batched brax State
    base_action: jax.Array  # a0_t [E, T_a, D_a] for the current frame
    instruction: jax.Array  # [E, D_l]
    retrieved: Retrieved  # for the current frame
    prev_tokens: jax.Array  # F_{t-1} (ResAct inputs)
    prev_action: jax.Array  # a_{t-1} executed (ResAct inputs)
    record: growth.EpisodeRecord | None = None  # the episodes as played, for the bank's growth (``bank.grow``)


def previous_step(done, tokens, executed, next_tokens, next_base):
    """(F_{t-1}, a_{t-1}) for the next decision, the ResAct-style inputs: this step's frame and executed action, or,
    for an env whose episode this step ended, the new episode's first frame and its base action, so that every
    episode's first decision sees F_t - F_{t-1} = 0 and a_{t-1} = a0_t (as the first episode does, ``init``)."""
    pick = lambda fresh, old: jnp.where(done.reshape(done.shape + (1,) * (fresh.ndim - 1)), fresh, old)
    return pick(next_tokens, tokens), pick(next_base, executed)


@struct.dataclass
class Carry:
    train: sac.TrainingState
    env: EnvCarry
    replay: replay_buffers.ReplayBufferState


@dataclasses.dataclass(frozen=True)
class Trainer:
    """Holds the static pieces (config, env, policy, replay buffer layout). The bank is an argument of every
    method, never a closure: jitting a method that closed over it would bake its arrays into the program. ``env``
    holds ``config.train.num_envs`` envs."""

    config: EFNConfig
    env: Any
    policy: Any
    # by name only: the number of envs is the config's (``config.train.num_envs``), never an argument here
    _: dataclasses.KW_ONLY
    axis_name: tuple[str, ...] | None = None  # data-parallel axes every group is mapped over (efn_jax.running.parallel)
    bank_axis: str | None = None  # the mesh axis a row-sharded bank is split along (None: a whole bank)
    horizon: int | None = None  # the env's longest episode: how much of each episode the growth record keeps
    # ``teacher(env_state, rng) -> latent action [T_a, D_a]``: what a controller that knows more than the base policy
    # would do at the actor's own states (the spec's demonstrator); read only by ``sac.teacher_weight``'s loss
    teacher: Callable | None = None

    def __post_init__(self):
        if self.config.bank.grow and (self.horizon is None or self.axis_name is not None):
            raise ValueError("a bank that grows in training (bank.grow) needs one data-parallel group and the "
                             "env's horizon")
        if self.config.sac.teacher_weight > 0 and self.teacher is None:
            raise ValueError(f"sac.teacher_weight ({self.config.sac.teacher_weight:g}) distils a teacher, and this "
                             "env family has none (its spec's demonstrator): set sac.teacher_weight=0")

    @property
    def _teaches(self) -> bool:
        return self.config.sac.teacher_weight > 0

    @property
    def replay_buffer(self):
        s = self.config.shapes
        zeros = lambda shape: jnp.zeros(shape, jnp.float32)
        dummy = sac.Transition(
            tokens=zeros(s.token_shape), next_tokens=zeros(s.token_shape), base_action=zeros(s.action_shape),
            next_base_action=zeros(s.action_shape), residual=zeros(s.action_shape),
            prev_tokens=self._replay_prev_tokens(zeros(s.token_shape)), prev_action=zeros(s.action_shape),
            row=zeros(()), next_row=zeros(()), reward=zeros(()), discount=zeros(()), mask=zeros(()), success=zeros(()),
            task_id=zeros(()), valid=zeros(()), next_valid=zeros(()), site=zeros(()) if self._reads_bank else None,
            teacher=zeros(s.action_shape) if self._teaches else None)
        return RingReplay(self.config.sac.replay_capacity, dummy, self.config.sac.batch_size)

    @property
    def _reads_bank(self) -> bool:
        """Whether the networks compute their own retrieval context over the bank's rows (R2A): the replay then
        keeps each transition's site, and the contexts carry ``memory``."""
        return self.config.method.inputs.bank_memory

    def _replay_prev_tokens(self, prev_tokens):
        """F_{t-1} as the replay stores it: whole for a learner that reads it (``inputs.prev_frame``, ResAct); for
        the others none of it (the channel axis cut to 0)."""
        return prev_tokens if self.config.method.inputs.prev_frame else prev_tokens[..., :0]

    @property
    def num_envs(self) -> int:
        return self.config.train.num_envs

    @property
    def learner(self) -> learners.Learner:
        return learners.of(self.config)

    def memory(self, bank):
        """The bank's rows as the learner's networks read them (R2A's; None for a learner whose networks read none);
        the bank is whole (R2A's neighbours are searched over every row, which a row-sharded bank does not hold)."""
        if not self._reads_bank:
            return None
        if self.bank_axis is not None:
            raise ValueError(f"{self.learner.declaration.style} networks read the whole bank; train with a replicated "
                             "bank")
        return self.learner.networks_memory(self.config, bank)

    # ------------------------------------------------------------------ data-parallel reductions
    def _sum(self, x):
        """Sum over all groups (identity with one group)."""
        return x if self.axis_name is None else jax.lax.psum(x, self.axis_name)

    def _mean(self, x):
        """Mean over all groups (identity with one group)."""
        return x if self.axis_name is None else jax.lax.pmean(x, self.axis_name)

    def _take(self):
        """How bank rows are read (``act.bank_rows``'s ``take``): plain indexing of a whole bank, or
        ``sharding.take_rows`` along ``bank_axis`` for a row-sharded one."""
        return None if self.bank_axis is None else functools.partial(take_rows, axis_name=self.bank_axis)

    # ------------------------------------------------------------------ env-side pieces
    def _observe(self, bank, env_state, rng, deterministic: bool):
        """Base latent action, instruction and retrieval for the frames in ``env_state``."""
        e = self.num_envs
        base_rng, ret_rng = jax.random.split(rng)
        with jax.named_scope("base_policy"):
            base = jax.vmap(self.policy.latent_action)(env_state, jax.random.split(base_rng, e))
            instruction = jax.vmap(self.policy.instruction)(env_state.info["task_id"])
        site = env_state.info.get("site")  # an env of deployment sites retrieves each env's own site's experience
        with jax.named_scope("retrieval"):
            if self.bank_axis is None:
                retrieved = retrieve(bank, mean_max_key(env_state.obs), instruction, ret_rng, self.config.retrieval,
                                     deterministic=deterministic, site=site)
            else:
                retrieved = retrieve_sharded(bank, mean_max_key(env_state.obs), instruction, ret_rng,
                                             self.config.retrieval, deterministic=deterministic,
                                             axis_name=self.bank_axis, site=site)
        return base, instruction, retrieved

    @property
    def _argmax(self) -> bool:
        """Whether training reads the best-scoring row, as the frozen evaluation does (``retrieval.selection``)."""
        return self.config.retrieval.selection == "argmax"

    def _env_carry(self, bank, env_state, rng) -> EnvCarry:
        base, instruction, retrieved = self._observe(bank, env_state, rng, deterministic=self._argmax)
        record = None
        if self.config.bank.grow:
            s = self.config.shapes
            record = growth.empty_record(self.num_envs, self.horizon, s.token_shape, s.action_shape)
        return EnvCarry(env_state, base, instruction, retrieved, env_state.obs, base, record)

    def init(self, rng, bank: ExperienceBank) -> Carry:
        env_rng, state_rng, obs_rng, replay_rng = jax.random.split(rng, 4)
        env_state = self.env.reset(env_rng)
        state = sac.init_training_state(self.config, state_rng, self.learner.networks_memory(self.config))
        return Carry(state, self._env_carry(bank, env_state, obs_rng),
                     self.replay_buffer.init(replay_rng))

    def _rewards(self, bank, ts: sac.TrainingState, ec: EnvCarry, next_state, residual):
        """Training reward, discount and mask for one actor step, plus the raw terms for logging."""
        cfg = self.config
        done = next_state.done.astype(bool)
        success = done & next_state.info["last_success"].astype(bool)
        sims = reward_lib.step_similarities(ec.env_state.obs, next_state.obs,
                                            row_tokens(bank, ec.retrieved.row, self._take()),
                                            row_tokens(bank, ec.retrieved.successor, self._take()))
        unit = residual / residual_lib.scale(cfg)
        dense, terms = reward_lib.shaped_reward(sims.s_next, sims.s_cur, sims.s_stay, cfg.reward, residual=unit)
        keep = ~done & ec.retrieved.valid if cfg.method.use_retrieval else ~done  # EFN learns from valid rows only
        norm = ts.reward_norm
        if cfg.method.reward_source == "env":  # the env's success, and Eq. 13's optional residual penalty
            reward = next_state.reward.astype(jnp.float32) + terms.residual
        else:
            reward = dense
            if cfg.reward_norm.enabled:
                norm = self._update_reward_norm(norm, dense, keep)
                reward = reward_lib.normalize(norm, dense, cfg.reward_norm.clip, cfg.reward_norm.gain)
        reward, discount, mask = sac.episode_ends(cfg, reward, keep, success)
        weights = keep.astype(jnp.float32)
        mean = lambda v, w: jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0)
        logs = {k: mean(v, weights) for k, v in dict(reward_raw=dense, **sims._asdict(),
                                                      **{f"r_{k}": v for k, v in terms._asdict().items()}).items()}
        logs["reward_train"] = mean(reward, mask)  # what the critic learns from, successes included
        return reward, discount, mask, success, norm, logs

    def _update_reward_norm(self, norm: reward_lib.RunningNorm, dense, keep) -> reward_lib.RunningNorm:
        """The running statistics after this step's kept dense rewards, over the envs of all groups together: the
        batch is every env's dense reward with the non-kept ones replaced by the mean of the kept ones; its mean
        and variance update the statistics (unchanged when no env kept its reward)."""
        kept = self._sum(jnp.sum(keep.astype(jnp.float32)))
        fill = self._sum(jnp.sum(jnp.where(keep, dense, 0.0))) / jnp.maximum(kept, 1.0)
        batch = jnp.where(keep, dense, fill)
        mean = self._mean(jnp.mean(batch))
        var = self._mean(jnp.mean(jnp.square(batch - mean)))
        momentum = self.config.reward_norm.momentum
        return _where(kept > 0, reward_lib.update_norm_moments(norm, mean, var, momentum), norm)

    def _actor_step(self, bank, ts: sac.TrainingState, ec: EnvCarry, memory=None):
        """One step of every env; ``memory``: ``self.memory(bank)`` (built here when None)."""
        cfg = self.config
        rng, act_rng, noise_rng, obs_rng, apply_rng, teacher_rng = jax.random.split(ts.rng, 6)
        memory = self.memory(bank) if memory is None else memory
        site = _site(ec.env_state) if self._reads_bank else None
        with jax.named_scope("actor"):
            ctx = learners.context(cfg, bank, ec.env_state.obs, ec.base_action, ec.retrieved.row, ec.prev_tokens,
                          ec.prev_action, take=self._take(), instruction=ec.instruction, memory=memory, site=site)
            residual, _ = sac.sample_action(cfg, ts.actor_params, ctx, act_rng)
            if cfg.method.deterministic:
                scale = residual_lib.scale(cfg)
                noise = EXPLORATION_NOISE * scale * jax.random.normal(noise_rng, residual.shape)
                residual = jnp.clip(residual + noise, -scale, scale)
            applied = self._applied(ts, ec, apply_rng)
            bound = self._range_bound(ts)
            residual = jnp.where(applied[:, None, None], jnp.clip(residual, -bound, bound), 0.0)
            executed = ctx.base_action + residual
        teacher = None
        if self._teaches:
            with jax.named_scope("teacher"):
                keys = jax.random.split(teacher_rng, self.num_envs)
                teacher = jax.vmap(self.teacher)(ec.env_state, keys).astype(jnp.float32) - ctx.base_action
        with jax.named_scope("env_step"):
            next_state = self.env.step(ec.env_state, jax.vmap(self.policy.decode)(executed))
        next_base, next_instruction, next_retrieved = self._observe(bank, next_state, obs_rng,
                                                                     deterministic=self._argmax)
        with jax.named_scope("reward"):
            reward, discount, mask, success, norm, logs = self._rewards(bank, ts, ec, next_state, residual)
        transition = sac.Transition(
            tokens=ec.env_state.obs, next_tokens=next_state.obs, base_action=ec.base_action,
            next_base_action=next_base, residual=residual,
            prev_tokens=self._replay_prev_tokens(ec.prev_tokens), prev_action=ec.prev_action,
            row=ec.retrieved.row.astype(jnp.float32), next_row=next_retrieved.row.astype(jnp.float32),
            reward=reward, discount=discount, mask=mask, success=success.astype(jnp.float32),
            task_id=ec.env_state.info["task_id"].astype(jnp.float32),
            valid=self._acts(ec.retrieved).astype(jnp.float32),
            next_valid=self._acts(next_retrieved).astype(jnp.float32),
            site=site.astype(jnp.float32) if self._reads_bank else None, teacher=teacher)
        done = next_state.done.astype(bool)
        record = ec.record
        if record is not None:
            record = growth.record_step(record, ec.env_state.obs, ec.base_action, executed, done,
                                        next_state.info["last_success"], ec.env_state.info["task_id"],
                                        _site(ec.env_state))
        next_ec = EnvCarry(next_state, next_base, next_instruction, next_retrieved,
                           *previous_step(done, ec.env_state.obs, executed, next_state.obs, next_base), record)
        episodes = jnp.sum(done)
        logs.update(
            episodes=episodes.astype(jnp.float32), successes=jnp.sum(success).astype(jnp.float32),
            episode_steps=jnp.sum(jnp.where(done, next_state.info["last_steps"], 0)).astype(jnp.float32),
            residual_norm=jnp.mean(jnp.sqrt(jnp.sum(jnp.square(residual), axis=(-2, -1)))),
            residual_applied=jnp.mean(applied.astype(jnp.float32)),
            residual_bound=jnp.asarray(bound, jnp.float32),
            retrieval_valid=jnp.mean(ec.retrieved.valid.astype(jnp.float32)),
            **retrieval_logs(bank, ec.retrieved, ec.env_state.info["task_id"]))
        ts = ts.replace(rng=rng, reward_norm=norm, env_steps=ts.env_steps + self._sum(self.num_envs))
        return ts, next_ec, transition, logs

    def _acts(self, retrieved: Retrieved):
        """[E] bool: where the actor's residual acts, as the deployed policy's does: every env for a learner without
        retrieval, else the envs whose retrieval found a row (``efn_jax.act`` executes a0 elsewhere)."""
        if not self.config.method.use_retrieval:
            return jnp.ones_like(retrieved.valid, bool)
        return retrieved.valid.astype(bool)

    def _applied(self, ts: sac.TrainingState, ec: EnvCarry, rng):
        """[E] bool: the envs whose decision executes the residual this step: where it acts (``_acts``), and with
        ``sac.progressive_steps`` each with probability min(1, env steps / progressive_steps)."""
        acts = self._acts(ec.retrieved)
        steps = self.config.sac.progressive_steps
        if not steps:
            return acts
        chance = jnp.minimum(1.0, ts.env_steps.astype(jnp.float32) / steps)
        return acts & (jax.random.uniform(rng, acts.shape) < chance)

    def _range_bound(self, ts: sac.TrainingState):
        """The executed residual's bound this step, latent units: ``sac.range_start`` of the range widening linearly
        to the whole range over ``sac.range_steps`` env steps."""
        s, scale = self.config.sac, residual_lib.scale(self.config)
        if not s.range_steps or s.range_start >= 1.0:
            return scale
        progress = jnp.minimum(1.0, ts.env_steps.astype(jnp.float32) / s.range_steps)
        return scale * (s.range_start + (1.0 - s.range_start) * progress)

    # ------------------------------------------------------------------ learner-side pieces
    def _batch_contexts(self, bank, batch: sac.Transition, memory=None):
        """c_t and c_{t+1} of a replay batch. Both read the episode's instruction at t: where the episode ended at
        t, c_{t+1} belongs to the next one, but such a transition is a terminal or masked out (``episode_ends``).
        R2A's contexts carry the bank rows (``memory``) and the episode's site: its networks compute u_t and u_{t+1}
        from them with the parameters of the step that reads them."""
        cfg = self.config
        instruction = site = None
        if reads_instruction(cfg):
            instruction = jax.vmap(self.policy.instruction)(batch.task_id.astype(jnp.int32))
        if self._reads_bank:
            memory = self.memory(bank) if memory is None else memory
            site = batch.site.astype(jnp.int32)
        ctx = learners.context(cfg, bank, batch.tokens, batch.base_action, batch.row, batch.prev_tokens,
                      batch.prev_action, take=self._take(), instruction=instruction, memory=memory, site=site)
        executed = ctx.base_action + batch.residual
        next_ctx = learners.context(cfg, bank, batch.next_tokens, batch.next_base_action, batch.next_row,
                           batch.tokens, executed, take=self._take(), instruction=instruction, memory=memory,
                           site=site)
        return ctx, next_ctx

    def _updates(self, bank, ts: sac.TrainingState, replay_state, memory=None):
        """``updates_per_step`` gradient steps, each on a fresh batch; returns (state, the replay's next sampling
        key, mean metrics). Only the key leaves: the buffer stays a read-only input of the learner's computation."""
        buffer = self.replay_buffer
        memory = self.memory(bank) if memory is None else memory

        def one(carry, _):
            ts, key = carry
            with jax.named_scope("replay_sample"):
                sampled, batch = buffer.sample(replay_state.replace(key=key))
                ctx, next_ctx = self._batch_contexts(bank, batch, memory)
            ts, metrics = sac.sgd_step(self.config, ts, ctx, next_ctx, batch, axis_name=self.axis_name)
            return (ts, sampled.key), metrics

        (ts, key), metrics = jax.lax.scan(one, (ts, replay_state.key), None, length=self.config.sac.updates_per_step)
        return ts, key, jax.tree.map(jnp.mean, metrics)

    def _learn(self, bank, ts: sac.TrainingState, replay_state, memory=None):
        """The gradient steps of one actor step, kept only once the replay holds a batch: (state, sampling key,
        metrics). The steps run unconditionally and a select keeps or drops them: a ``lax.cond`` here would make
        the GPU runtime copy its predicate to the host and wait, once per actor step, for the few steps at the
        start where the replay is short of a batch (what those compute on, an unfilled buffer, is discarded)."""
        ready = self.replay_buffer.size(replay_state) >= self.config.sac.batch_size
        if self.axis_name is not None:  # every group stores as much; one gate for all (the updates reduce over them)
            ready = jax.lax.pmin(ready.astype(jnp.int32), self.axis_name) > 0
        learned, key, metrics = self._updates(bank, ts, replay_state, memory)
        zero_metrics = jax.tree.map(jnp.zeros_like, metrics)
        ts, key, metrics = _where(ready, (learned, key, metrics), (ts, replay_state.key, zero_metrics))
        return ts, key, dict(metrics, updating=ready.astype(jnp.float32))

    def _train_step(self, bank, carry: Carry, memory=None):
        """One actor step and its gradient steps. The gradient steps learn from the replay as it stands before this
        actor step's transitions arrive, so that both depend only on the current parameters; the new transitions are
        sampled from the next actor step on."""
        learn_rng, act_rng = jax.random.split(carry.train.rng)
        with jax.named_scope("grad_steps"):
            learned, replay_key, sgd_metrics = self._learn(bank, carry.train.replace(rng=learn_rng), carry.replay,
                                                           memory)
        acted, ec, transition, logs = self._actor_step(bank, carry.train.replace(rng=act_rng), carry.env, memory)
        with jax.named_scope("replay_insert"):
            replay_state = self.replay_buffer.insert(carry.replay.replace(key=replay_key), transition)
        ts = learned.replace(rng=acted.rng, reward_norm=acted.reward_norm, env_steps=acted.env_steps)
        logs.update(sgd_metrics)
        return Carry(ts, ec, replay_state), logs

    def grow_bank(self, bank: ExperienceBank, carry: Carry, first_own_uid: int):
        """The training bank after the epoch: each env's last successful episode appended while its task and site
        hold fewer than ``bank.grow_cap`` of the policy's own rollouts (``growth.grow_from_record``). Returns (bank,
        carry with nothing pending, rollouts admitted). Rows already stored never change, so the replay's rows keep
        pointing at what they retrieved. Jit with ``static_argnums=2`` and the bank donated."""
        record = carry.env.record
        instructions = jax.vmap(self.policy.instruction)(record.pending_task)
        bank, record, admitted = growth.grow_from_record(bank, record, instructions, self.config.bank.grow_cap,
                                                         first_own_uid)
        carry = carry.replace(env=carry.env.replace(record=record))
        return bank, carry, jnp.sum(admitted)

    def epoch(self, carry: Carry, bank: ExperienceBank, num_steps: int):
        """``num_steps`` actor steps (each with its gradient steps) in one scan; returns epoch means/sums.
        Jit with ``static_argnums=2``."""
        memory = self.memory(bank)  # R2A: the bank rows' frozen features, once for the whole epoch
        carry, logs = jax.lax.scan(lambda c, _: self._train_step(bank, c, memory), carry, None, length=num_steps)
        summed = {k: self._sum(jnp.sum(logs[k])) for k in ("episodes", "successes", "episode_steps")}
        metrics = jax.tree.map(lambda x: self._mean(jnp.mean(x)), logs)
        metrics.update(summed)
        metrics["success_rate"] = summed["successes"] / jnp.maximum(summed["episodes"], 1.0)
        metrics["episode_length"] = summed["episode_steps"] / jnp.maximum(summed["episodes"], 1.0)
        metrics["env_steps"] = carry.train.env_steps
        metrics["grad_steps"] = carry.train.grad_steps
        return carry, metrics
