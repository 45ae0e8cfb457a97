"""Frozen evaluation with live experience growth (paper Sec. 3.4, Sec. 4, App. B.4): the eval loop's pieces.

Every weight is frozen. Episodes run in *waves* of ``num_envs`` batched envs (one episode per env, ``collect.
run_episodes``); after each wave the finished rollouts that succeeded are appended to the bank under the
per-task volume cap ``vol`` (counted in rollouts) with the bank's retention rule, so later waves retrieve from a
larger bank. Nothing else changes between waves.

* ``starting_bank``: the eval bank. A fresh bank with room for the offline bank's rollouts plus ``max_vol``
  rollouts per task of the suite, the offline rollouts copied in (insertion order kept) and no cap yet; every
  retrieval-based method (kNN-RAG, EFN at each Vol) starts from this same bank and ``with_vol`` only sets the
  cap that growth obeys. The cap counts every stored rollout of a task, offline ones included. The paper calls
  Vol "the maximum number of stored transitions per task"; SPEC.md decides to count it in rollouts, as here.
  With room for offline + max_vol per task the bank never needs a global eviction.
* ``make_rollout``: ONE jitted program for all methods (``lax.switch`` on a traced method index, so a suite
  compiles its MJX rollout once): ``base`` executes a0_t; ``knn_rag`` executes the stored latent action of the
  nearest bank row (deterministic retrieval with the instruction filter, no efficiency prior) and falls back to
  a0_t when there is no candidate; ``efn`` is ``efn_jax.act`` (argmax retrieval, squashed-mean residual;
  optionally a low-temperature retrieval sample); ``resact`` is the frozen ResAct-style controller of a
  checkpoint trained with ``train.py --no_retrieval`` (``Trainer.controller``). Every branch records the
  executed latent action and the retrieved row in ``EvalInfo``.
* ``grow``: appends one wave. ``admit="success"`` (default) offers only finished, successful rollouts (the env's
  success flag, or ``similarity_success``: the App. C.1 detector, the final frame's Sinkhorn similarity to the
  stored successful final frames of the same task above a threshold); ``admit="all"`` offers every finished
  rollout (the paper's success-only vs all-rollouts comparison).
* ``Evaluator.run``: the host-side wave loop for one method, returning per-episode outcomes and the growth
  curve (success of each wave vs rollouts stored when it started).

The module never imports ``envs``: ``env`` is any brax-style batched, auto-resetting env whose ``reset`` takes
one key, and ``policy`` the frozen base policy (``efn_jax.interface.BasePolicy``).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax import bank as bank_lib
from efn_jax.act import act, actor_variables, retrieved_context
from efn_jax.bank import ExperienceBank
from efn_jax.collect import Episodes, run_episodes
from efn_jax.config import EFNConfig
from efn_jax.keys import mean_max_key
from efn_jax.networks import Actor, base_action, deterministic_residual
from efn_jax.retrieval import RetrievalConfig, Retrieved, retrieve
from efn_jax.reward import RewardConfig, shaped_reward
from efn_jax.similarity import sinkhorn_similarity

METHODS = ("base", "knn_rag", "resact", "efn")
BRANCH = {"base": 0, "knn_rag": 1, "efn": 2, "resact": 3}  # lax.switch index of each method
GROWS = ("knn_rag", "efn")  # the retrieval-based methods, which grow the bank
ADMIT = ("success", "all")
DETECTORS = ("env", "similarity")
DEFAULT_SIMILARITY_THRESHOLD = 0.9


class EvalInfo(NamedTuple):
    """What a controller did at one decision, per env (stacked [T, E, ...] by ``run_episodes``)."""

    executed: jax.Array  # [E, T_a, D_a] float32 the latent action sent to decode
    row: jax.Array  # [E] int32 retrieved bank row (0 when none / not a retrieval method)
    successor: jax.Array  # [E] int32 its successor row (0 when none)
    prob: jax.Array  # [E] float32 retrieval probability of the row
    valid: jax.Array  # [E] bool: a row was retrieved


# ----------------------------------------------------------------------------------------------- the bank

def starting_bank(offline: ExperienceBank, *, max_vol: int, num_suite_tasks: int, slot_len: int,
                  retention: str = "shortest_success", seed: int = 0) -> ExperienceBank:
    """The eval bank shared by every retrieval-based method: room for the offline rollouts plus ``max_vol``
    rollouts per suite task, in slots of ``max(slot_len, offline.slot_len)`` rows; the offline rollouts are
    copied in insertion order (their success flags, tasks, lengths and instruction embeddings kept). No cap
    is set (``vol=None``), so the copy keeps every offline rollout; ``with_vol`` sets the growth cap."""
    if int(max_vol) < 1 or int(num_suite_tasks) < 1:
        raise ValueError(f"max_vol ({max_vol}) and num_suite_tasks ({num_suite_tasks}) must be >= 1")
    slots, lengths = bank_lib.stored_rollouts(offline)
    n = len(slots)
    slot_len = max(int(slot_len), offline.slot_len)
    max_rollouts = n + int(max_vol) * int(num_suite_tasks)
    bank = bank_lib.create(max_rollouts * slot_len, offline.token_shape, offline.action_shape,
                           offline.instruction_dim, max_rollouts, num_tasks=offline.num_tasks, vol=None,
                           retention=retention, token_dtype=offline.tokens.dtype, seed=seed)
    if n == 0:
        return bank
    s = offline.slot_len
    idx = jnp.asarray(slots, jnp.int32)
    tokens = offline.tokens.reshape((offline.max_rollouts, s) + offline.token_shape)[idx]
    actions = offline.actions.reshape((offline.max_rollouts, s) + offline.action_shape)[idx]
    return _append_copy(bank, tokens, actions, offline.rollout_instruction[idx], offline.rollout_success[idx],
                        offline.rollout_task[idx], jnp.asarray(lengths, jnp.int32))


@functools.partial(jax.jit, donate_argnums=0)
def _append_copy(bank, tokens, actions, instructions, success, tasks, lengths):
    return bank_lib.append_rollouts(bank, tokens, actions, instructions, success, tasks, lengths)


def with_vol(bank: ExperienceBank, vol: int | None) -> ExperienceBank:
    """The same arrays under the per-task cap ``vol`` (rollouts; None = no cap). ``vol`` and ``retention`` are
    static fields of the bank, so this is free."""
    if vol is not None and int(vol) < 1:
        raise ValueError(f"vol must be None or >= 1, got {vol}")
    return bank.replace(vol=None if vol is None else int(vol))


def suite_counts(bank: ExperienceBank, task_ids) -> np.ndarray:
    """Stored rollouts of each of ``task_ids`` (host)."""
    return np.asarray(bank_lib.task_counts(bank))[np.asarray(task_ids, int)]


# ----------------------------------------------------------------------------------------------- controllers

def knn_rag_action(bank: ExperienceBank, tokens, base, instruction, rng, config: RetrievalConfig):
    """kNN-RAG (App. B.4): the single nearest bank step by cosine of the mean-max keys (EFN's keys and instruction
    filter, the stand-in for the paper's joint visual-language key; argmax), whose stored latent action is
    executed exactly; the base action ``base`` where there is no candidate. Returns (executed, Retrieved).

    The efficiency prior is off: App. B.4 selects the nearest neighbour by cosine alone. Copying is brittle here
    as in the paper: an episode that drifts off the stored states retrieves the same early step again and again
    and stalls until the horizon."""
    config = dataclasses.replace(config, use_efficiency_prior=False)
    found = retrieve(bank, mean_max_key(tokens), instruction, rng, config, deterministic=True)
    executed = jnp.where(found.valid[..., None, None], bank.actions[found.row], jnp.asarray(base, jnp.float32))
    return executed, found


def efn_action(params, bank: ExperienceBank, tokens, base, instruction, rng, config: EFNConfig,
               retrieval_temperature: float | None = None):
    """Frozen EFN decision: ``efn_jax.act(..., deterministic=True)`` (argmax retrieval, scale*tanh(mean)), or,
    with ``retrieval_temperature`` > 0, a retrieval sample from softmax(s~/temperature) over the top-k with the
    same deterministic residual. Returns (executed, (row, successor, prob, valid))."""
    if not retrieval_temperature:
        executed, info = act(params, bank, tokens, base, instruction, rng, config, deterministic=True)
        return executed, (info.row, info.successor, info.prob, info.valid)
    rcfg = dataclasses.replace(config.retrieval, temperature=float(retrieval_temperature))
    tokens = jnp.asarray(tokens, jnp.float32)
    found = retrieve(bank, mean_max_key(tokens), instruction, rng, rcfg, deterministic=False)
    a0 = base_action(jnp.asarray(base, jnp.float32), config)
    ret_tokens, ret_action = retrieved_context(bank, found.row)
    mean, _ = Actor(config).apply(actor_variables(params), tokens, a0, ret_tokens, ret_action)
    residual = jnp.where(found.valid[..., None, None], deterministic_residual(mean, config.network.residual_scale), 0.)
    return a0 + residual, (found.row, found.successor, found.prob, found.valid)


def initial_memory(config: EFNConfig, num_envs: int):
    """The controllers' carry: ResAct's (F_{t-1}, a_{t-1}, started); the other methods pass it through."""
    s = config.shapes
    return (jnp.zeros((num_envs,) + s.token_shape, jnp.float32), jnp.zeros((num_envs,) + s.action_shape, jnp.float32),
            jnp.zeros((), bool))


def make_controller(policy, config: EFNConfig, bank: ExperienceBank, efn_params, method, *,
                    resact_config: EFNConfig | None = None, resact_params=None,
                    retrieval_temperature: float | None = None) -> Callable:
    """A ``collect.run_episodes`` controller that runs ``method`` (a traced ``BRANCH`` index) via ``lax.switch``.

    ``config``: the EFN checkpoint's config (its retrieval settings also serve kNN-RAG); ``resact_config`` /
    ``resact_params``: the ResAct checkpoint, or None (then index 3 is not available).
    """
    from efn_jax.training import Trainer  # local: the learner pulls in brax's replay buffers

    def control(env_state, base, memory, rng):
        e = base.shape[0]
        base = jnp.asarray(base, jnp.float32)
        instruction = jax.vmap(policy.instruction)(env_state.info["task_id"])
        zero_i, zero_f, zero_b = jnp.zeros((e,), jnp.int32), jnp.zeros((e,), jnp.float32), jnp.zeros((e,), bool)
        tokens = env_state.obs

        def info(executed, row=zero_i, successor=zero_i, prob=zero_f, valid=zero_b):
            return EvalInfo(executed.astype(jnp.float32), row.astype(jnp.int32), successor.astype(jnp.int32),
                            prob.astype(jnp.float32), valid.astype(bool))

        def base_branch(memory):
            return base, memory, info(base)

        def knn_branch(memory):
            executed, found = knn_rag_action(bank, tokens, base, instruction, rng, config.retrieval)
            return executed, memory, info(executed, found.row, found.successor, found.prob, found.valid)

        def efn_branch(memory):
            executed, (row, successor, prob, valid) = efn_action(efn_params, bank, tokens, base, instruction, rng,
                                                                  config, retrieval_temperature)
            return executed, memory, info(executed, row, successor, prob, valid)

        branches = [base_branch, knn_branch, efn_branch]
        if resact_config is not None:
            def resact_branch(memory):
                trainer = Trainer(config=resact_config, env=None, policy=policy, num_envs=e)
                ctrl = trainer.controller(resact_params, bank=bank)
                executed, (prev_tokens, prev_action, started), _ = ctrl(env_state, base, memory, rng)
                memory = (prev_tokens.astype(jnp.float32), prev_action.astype(jnp.float32), started)
                return executed.astype(jnp.float32), memory, info(executed)

            branches.append(resact_branch)
        return jax.lax.switch(method, branches, memory)

    return control


def make_rollout(env, policy, config: EFNConfig, num_envs: int, num_steps: int, *,
                 resact_config: EFNConfig | None = None, retrieval_temperature: float | None = None):
    """``rollout(bank, efn_params, resact_params, method, rng) -> Episodes`` (recorded, ``info``: EvalInfo
    [T, E]), jitted once for every method. Pass ``bank`` with ``vol=None`` (``with_vol(bank, None)``) so that
    banks under different caps share the compiled program."""

    def rollout(bank, efn_params, resact_params, method, rng):
        control = make_controller(policy, config, bank, efn_params, method, resact_config=resact_config,
                                  resact_params=resact_params, retrieval_temperature=retrieval_temperature)
        return run_episodes(env, policy, control, initial_memory(config, num_envs), num_envs, num_steps, rng,
                            record=True)

    return jax.jit(rollout)


# ----------------------------------------------------------------------------------------------- growth

def final_frames(episodes: Episodes) -> jax.Array:
    """[E, L, C]: the last recorded frame of each episode (the frame of its last decision)."""
    last = jnp.clip(episodes.steps - 1, 0, episodes.tokens.shape[1] - 1)
    return jnp.take_along_axis(episodes.tokens, last[:, None, None, None], axis=1)[:, 0]


def similarity_success(bank: ExperienceBank, frames, task_id, threshold: float = DEFAULT_SIMILARITY_THRESHOLD,
                       k: int = 8):
    """App. C.1 success detector: an episode counts as successful when its final frame's Sinkhorn similarity to
    the nearest stored *successful* final frame of the same task (best of the ``k`` closest by mean-max key
    cosine) reaches ``threshold``. ``frames [E, L, C]``, ``task_id [E]`` -> (success [E] bool, best sim [E])."""
    s_len = bank.slot_len
    final_rows = jnp.arange(bank.max_rollouts, dtype=jnp.int32) * s_len + jnp.clip(bank.rollout_length - 1, 0)
    ok = bank.rollout_valid & bank.rollout_success & (bank.rollout_length > 0)
    ref_keys = bank.keys[final_rows]  # [R, C]
    query = mean_max_key(frames)  # [E, C]
    cos = query @ ref_keys.T
    same = ok[None, :] & (bank.rollout_task[None, :] == jnp.asarray(task_id, jnp.int32)[:, None])
    cos = jnp.where(same, cos, -jnp.inf)
    k = min(int(k), bank.max_rollouts)
    top, slots = jax.lax.top_k(cos, k)  # [E, k]
    refs = bank.tokens[final_rows[slots]].astype(jnp.float32)  # [E, k, L, C]
    sims = sinkhorn_similarity(jnp.asarray(frames, jnp.float32)[:, None], refs)
    best = jnp.max(jnp.where(jnp.isfinite(top), sims, 0.0), axis=-1)
    return (best >= threshold) & jnp.isfinite(top[:, 0]), best


def admission(episodes: Episodes, admit: str = "success", success=None) -> jax.Array:
    """[E] bool: which rollouts of a wave are offered to the bank. ``success`` overrides the env's flag."""
    if admit not in ADMIT:
        raise ValueError(f"admit must be one of {ADMIT}, got {admit!r}")
    finished = episodes.finished
    if admit == "all":
        return finished
    return finished & (episodes.success if success is None else success)


def grow(bank: ExperienceBank, episodes: Episodes, instructions, admit: str = "success", success=None):
    """Offer one wave's rollouts to the bank (in env order) under its cap and retention rule.

    ``instructions [E, D_l]``; ``success [E]`` (optional) replaces the env's flag both for admission and as the
    stored success flag (the similarity detector). Returns (bank, offered [E], admitted [E]).
    """
    stored_success = episodes.success if success is None else success
    offered = admission(episodes, admit, stored_success)
    t = min(episodes.tokens.shape[1], bank.slot_len)
    bank, admitted, _ = bank_lib.append_rollouts_info(
        bank, episodes.tokens[:, :t], episodes.base_actions[:, :t], instructions, stored_success,
        episodes.task_id, jnp.minimum(episodes.steps, t), admit=offered)
    return bank, offered, admitted


def make_grow(policy, admit: str = "success", detector: str = "env",
              threshold: float = DEFAULT_SIMILARITY_THRESHOLD):
    """Jitted ``grow_fn(bank, episodes) -> (bank, offered, admitted, detected_success)`` (bank donated)."""
    if detector not in DETECTORS:
        raise ValueError(f"success detector must be one of {DETECTORS}, got {detector!r}")

    def grow_fn(bank, episodes):
        instructions = jax.vmap(policy.instruction)(episodes.task_id)
        if detector == "similarity":
            success, _ = similarity_success(bank, final_frames(episodes), episodes.task_id, threshold)
        else:
            success = episodes.success
        bank, offered, admitted = grow(bank, episodes, instructions, admit, success)
        return bank, offered, admitted, success

    return jax.jit(grow_fn, donate_argnums=0)


# ----------------------------------------------------------------------------------------------- analysis

@functools.partial(jax.jit, static_argnames=("reward_config",))
def reward_along_rollout(bank: ExperienceBank, tokens, rows, successors, reward_config: RewardConfig = RewardConfig()):
    """Eq. 13 terms along one recorded rollout (the paper's Fig. 4): for t = 0..T-2,
    s_next = sim(F_{t+1}, F-hat+), s_cur = sim(F_t, F-hat), s_stay = sim(F_{t+1}, F_t) against the row retrieved at
    t and its successor. ``tokens [T, L, C]``, ``rows``/``successors [T]`` -> dict of [T-1] arrays."""
    tokens = jnp.asarray(tokens, jnp.float32)
    cur, nxt = tokens[:-1], tokens[1:]
    s_next = sinkhorn_similarity(nxt, bank.tokens[successors[:-1]].astype(jnp.float32))
    s_cur = sinkhorn_similarity(cur, bank.tokens[rows[:-1]].astype(jnp.float32))
    s_stay = sinkhorn_similarity(nxt, cur)
    reward, terms = shaped_reward(s_next, s_cur, s_stay, reward_config)
    return dict(reward=reward, s_next=s_next, s_cur=s_cur, s_stay=s_stay, **terms._asdict())


def topk_example(bank: ExperienceBank, frame, instruction, rng, config: RetrievalConfig) -> Retrieved:
    """Sampled retrieval (``deterministic=False``) for one frame: its ``topk_scores`` and ``topk_probs`` are the
    App. Fig. B.1 bars (similarity vs sampling probability)."""
    return jax.jit(retrieve, static_argnames=("config", "deterministic"))(
        bank, mean_max_key(jnp.asarray(frame, jnp.float32)), jnp.asarray(instruction), rng, config=config,
        deterministic=False)


# ----------------------------------------------------------------------------------------------- the wave loop

@dataclasses.dataclass
class MethodRun:
    """Per-episode outcomes of one method over all its waves, plus the growth curve."""

    success: np.ndarray  # [N] bool
    steps: np.ndarray  # [N] int
    finished: np.ndarray  # [N] bool
    task_id: np.ndarray  # [N] int
    curve: list  # per wave: {"wave", "warmup", "stored_rollouts", "episodes", "success", "offered", "admitted"}
    first_wave: Any = None  # the first scored wave's Episodes (device arrays), kept for plots when asked
    first_bank: Any = None  # the bank that wave retrieved from
    bank: Any = None  # the bank after the last wave (retrieval-based methods)
    wall_s: float = 0.0

    @property
    def waves(self) -> int:
        """Scored waves."""
        return sum(not c.get("warmup", False) for c in self.curve)


WARMUP_STREAM = 1_000_003  # warm-up waves draw from their own key stream, disjoint from the scored waves'


def wave_key(rng, wave: int, warmup: bool = False):
    """The key of scored wave ``wave`` (or of warm-up wave ``wave``): the same for every method, so all methods
    see the same resets (tasks, layouts) and the same base-policy noise in the same wave (common random
    numbers); warm-up waves use a separate stream, so the scored episodes do not depend on ``warmup_waves``."""
    if warmup:
        rng = jax.random.fold_in(rng, WARMUP_STREAM)
    return jax.random.fold_in(rng, wave)


def planned_waves(episodes_per_task: int, num_tasks: int, num_envs: int, min_waves: int = 1) -> int:
    """Waves expected to give ``episodes_per_task`` episodes per task with tasks drawn uniformly."""
    return max(int(min_waves), math.ceil(episodes_per_task * num_tasks / num_envs))


class Evaluator:
    """Holds one suite's jitted rollout (every method) and growth functions."""

    def __init__(self, env, policy, config: EFNConfig, efn_params, num_envs: int, num_steps: int, *,
                 resact_config: EFNConfig | None = None, resact_params=None,
                 retrieval_temperature: float | None = None):
        """``config``/``efn_params``: the EFN checkpoint (its retrieval settings serve kNN-RAG too);
        ``resact_config``/``resact_params``: the ResAct checkpoint, or None. Both parameter sets are arguments of
        the compiled rollout, not constants baked into it."""
        if (resact_config is None) != (resact_params is None):
            raise ValueError("pass both resact_config and resact_params, or neither")
        self.env, self.policy, self.config = env, policy, config
        self.efn_params, self.resact_params = efn_params, resact_params
        self.num_envs, self.num_steps = int(num_envs), int(num_steps)
        self.resact_config = resact_config
        self.rollout = make_rollout(env, policy, config, self.num_envs, self.num_steps,
                                    resact_config=resact_config, retrieval_temperature=retrieval_temperature)
        self._grow: dict = {}

    def grow_fn(self, admit: str, detector: str, threshold: float):
        key = (admit, detector, float(threshold))
        if key not in self._grow:
            self._grow[key] = make_grow(self.policy, admit, detector, threshold)
        return self._grow[key]

    def run(self, method: str, bank: ExperienceBank, rng, *, task_ids, episodes_per_task: int,
            vol: int | None = None, admit: str = "success",
            detector: str = "env", threshold: float = DEFAULT_SIMILARITY_THRESHOLD, min_waves: int = 1,
            max_waves: int | None = None, warmup_waves: int = 0, keep_first_wave: bool = False,
            on_wave: Callable | None = None) -> MethodRun:
        """Waves until every task in ``task_ids`` has ``episodes_per_task`` finished episodes (and at least
        ``min_waves``). Retrieval-based methods (``GROWS``) grow a copy of ``bank`` under ``vol`` after each
        wave; ``base`` and ``resact`` leave it alone. ``warmup_waves`` (growth methods only) first run that many
        unscored waves that only grow the bank (their own key stream), so the scored waves start from a bank
        filled towards ``vol``. ``on_wave(curve_point)`` is called after each wave (warm-up ones included)."""
        if method not in BRANCH:
            raise ValueError(f"unknown method {method!r}; use one of {METHODS}")
        if method == "resact" and self.resact_config is None:
            raise ValueError("resact needs an Evaluator built with resact_config and resact_params")
        t0 = time.time()
        task_ids = [int(t) for t in task_ids]
        planned = planned_waves(episodes_per_task, len(task_ids), self.num_envs, min_waves)
        max_waves = max_waves or 4 * planned + 8
        grows = method in GROWS
        grow_fn = self.grow_fn(admit, detector, threshold) if grows else None
        live = with_vol(jax.tree.map(jnp.copy, bank), vol) if grows else with_vol(bank, None)
        index = jnp.int32(BRANCH[method])
        out = dict(success=[], steps=[], finished=[], task_id=[])
        curve, first, first_bank = [], None, None
        for w in range(int(warmup_waves) if grows else 0):
            stored = int(bank_lib.num_rollouts(live))
            eps = self.rollout(with_vol(live, None), self.efn_params, self.resact_params, index,
                               wave_key(rng, w, warmup=True))
            live, offered, admitted, _ = grow_fn(live, eps)
            fin, ok = np.asarray(eps.finished), np.asarray(eps.success)
            curve.append(dict(wave=w, warmup=True, stored_rollouts=stored, episodes=int(fin.sum()),
                              success=100.0 * float(np.sum(ok & fin)) / max(int(fin.sum()), 1),
                              offered=int(np.sum(offered)), admitted=int(np.sum(admitted))))
            if on_wave is not None:
                on_wave(curve[-1])
        counts = np.zeros(len(task_ids), int)
        wave = 0
        while wave < max_waves and (wave < planned or counts.min() < episodes_per_task):
            stored = int(bank_lib.num_rollouts(live))
            eps = self.rollout(with_vol(live, None), self.efn_params, self.resact_params, index,
                               wave_key(rng, wave))
            offered = admitted = np.zeros(self.num_envs, bool)
            if keep_first_wave and wave == 0:  # the episodes and the bank they retrieved from (before growth)
                first, first_bank = eps, (jax.tree.map(jnp.copy, live) if grows else live)
            if grows:
                live, offered, admitted, _ = grow_fn(live, eps)
                offered, admitted = np.asarray(offered), np.asarray(admitted)
            host = {k: np.asarray(getattr(eps, k)) for k in out}
            for k in out:
                out[k].append(host[k])
            fin = host["finished"]
            counts += np.array([np.sum(fin & (host["task_id"] == t)) for t in task_ids])
            curve.append(dict(wave=wave, warmup=False, stored_rollouts=stored, episodes=int(fin.sum()),
                              success=100.0 * float(np.sum(host["success"] & fin)) / max(int(fin.sum()), 1),
                              offered=int(offered.sum()), admitted=int(admitted.sum())))
            wave += 1
            if on_wave is not None:
                on_wave(curve[-1])
        result = MethodRun(**{k: np.concatenate(v) for k, v in out.items()}, curve=curve, first_wave=first,
                           first_bank=first_bank, bank=live if grows else None)
        result.wall_s = time.time() - t0
        return result
