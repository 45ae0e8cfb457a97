"""The compiled evaluation rollout of every method and the wave loop that runs it (paper Sec. 3.4, Sec. 4, App. B.4).

Every weight is frozen. Episodes run in *waves* of ``num_envs`` batched envs (one episode per env,
``collect.run_episodes``); after each wave the finished rollouts that succeeded are appended to the bank under the
per-task volume cap ``vol`` (counted in rollouts) with the bank's retention rule (``efn_jax.memory.growth``), so later
waves retrieve from a larger bank. Nothing else changes between waves.

``Evaluator`` holds ONE jitted rollout for every method (``controllers.switch`` on a traced method index, so a
suite compiles its MJX rollout once): ``base`` executes a0_t; ``knn_rag`` copies the nearest bank step's latent
action; the main learner (EFN) is ``efn_jax.act`` (argmax retrieval or a low-temperature sample, squashed-mean
residual); the baselines of App. B.4 come from their own checkpoints (``BASELINES``), each row the learner's own
(``Learner.evaluation_branch``): the frozen ResAct-style residual, the frozen R2A-style residual with its retrieval
context over the live bank, the GC-TTT-style residual whose output head every env adapts on its checkpoint's
replay D before its episode (the adaptation is part of the compiled rollout; the pre-trained weights are what the
next wave starts from). ``Evaluator.run`` is the host-side wave loop for one method, returning per-episode outcomes
and the growth curve (success of each wave vs rollouts stored when it started). The methods of ``GROWS`` (kNN-RAG
and the learners declared to grow: R2A, EFN) grow the bank they retrieve from; GC-TTT's D stays what pre-training
left.

The module never imports ``envs``: ``env`` is any brax-style batched, auto-resetting env whose ``reset`` takes one key,
and ``policy`` the frozen base policy (``efn_jax.interface.BasePolicy``). ``efn_jax.evaluation.pipeline`` runs a whole
evaluation on top of it.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax import learners
from efn_jax.config import EFNConfig
from efn_jax.evaluation.live_growth import DEFAULT_SIMILARITY_THRESHOLD, make_grow
from efn_jax.learning import controllers
from efn_jax.learning.controllers import Branch
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.bank import ExperienceBank
from efn_jax.memory.collect import run_episodes
from efn_jax.memory.growth import with_vol

BASE, KNN_RAG = "base", "knn_rag"  # the methods that are no learner: the frozen base policy, kNN-RAG
MAIN = learners.MAIN
CURRENT_FRAME = "efn_current"  # the main learner with the current frame as its retrieved context (dependence)
METHODS = (BASE, KNN_RAG) + learners.table_order()  # the rows of Table 1, in the paper's order
BASELINES = learners.baselines()  # the learned baselines of App. B.4, each from its own checkpoint
# controllers.switch index of the controllers every rollout holds; the baselines an Evaluator holds follow, in
# BASELINES order (``Evaluator.branch``)
BRANCH = {BASE: 0, KNN_RAG: 1, MAIN: 2, CURRENT_FRAME: 3}
# the methods that grow the bank they retrieve from, and those whose every decision reads one retrieved bank row
GROWS = (KNN_RAG,) + tuple(n for n in learners.table_order() if learners.get(n).declaration.grows)
RETRIEVES = (KNN_RAG,) + tuple(n for n in learners.table_order() if learners.get(n).declaration.retrieves)


def retrieval_sums(bank: ExperienceBank, episodes, row_task=None) -> dict:
    """What a wave's decisions retrieved (host floats, to be summed over waves; ``retrieval_quality`` divides):
    decisions, those that found a row, of those the rows from a rollout of the episode's own task and from a
    successful rollout, and the sum (and count) of ``EvalInfo.relation`` where the env reports it. ``row_task`` [N]:
    the task each row's content truly comes from (default: its rollout's label, which a relabelled bank changes)."""
    info = episodes.info
    t = info.row.shape[0]
    alive = np.arange(t)[:, None] < np.asarray(episodes.steps)[None, :]  # [T, E]
    found = alive & np.asarray(info.valid)
    slots = np.asarray(info.row) // bank.slot_len
    if row_task is None:
        row_task = np.repeat(np.asarray(bank.rollout_task), bank.slot_len)
    same_task = np.asarray(row_task)[np.asarray(info.row)] == np.asarray(episodes.task_id)[None, :]
    success = np.asarray(bank.rollout_success)[slots]
    out = dict(decisions=float(alive.sum()), retrieved=float(found.sum()), same_task=float((found & same_task).sum()),
               from_success=float((found & success).sum()))
    if info.relation is not None:
        rel = np.asarray(info.relation)
        ok = found & np.isfinite(rel)
        out.update(relation_sum=float(np.where(ok, rel, 0.0).sum()), relation_count=float(ok.sum()))
    return out


def retrieval_quality(sums: dict | None) -> dict | None:
    """Shares (%) of the decisions that retrieved a row, and of those retrieved from the episode's own task and
    from successful rollouts, and the mean relation cosine (``retrieval_sums``)."""
    if not sums:
        return None
    found = max(sums["retrieved"], 1.0)
    out = dict(retrieved=100.0 * sums["retrieved"] / max(sums["decisions"], 1.0),
               same_task=100.0 * sums["same_task"] / found, from_success=100.0 * sums["from_success"] / found)
    if sums.get("relation_count"):
        out["relation_cos"] = sums["relation_sum"] / sums["relation_count"]
    return out
WARMUP_STREAM = 1_000_003  # warm-up waves draw from their own key stream, disjoint from the scored waves'


class Baseline(NamedTuple):
    """A baseline's trained policy: its config, actor variables and (GC-TTT: the replay D's) bank."""

    config: EFNConfig
    params: Any
    bank: Any = None


def baseline_args(baselines: dict) -> dict:
    """The baselines' arrays as the compiled rollout takes them: {name: actor variables}, GC-TTT's with its bank."""
    return {name: learners.get(name).export_args(b) for name, b in baselines.items()}


def _branches(env, policy, config: EFNConfig, baselines: dict, bank, efn_params, args, num_envs: int,
              retrieval_temperature) -> list[Branch]:
    """The rollout's branches in ``BRANCH`` order, then one per baseline of ``baselines`` ({name: config}). A main
    checkpoint whose policy retrieves no row serves kNN-RAG (its bank and retrieval settings) and the baselines
    alone: its own rows hold the base policy."""
    held = [controllers.base(), controllers.knn_rag(policy, bank, config.retrieval)]
    if config.method.use_retrieval:
        held += [controllers.efn(policy, config, efn_params, bank, retrieval_temperature),
                 controllers.efn_current_frame(policy, config, efn_params)]
    else:
        held += [controllers.base(), controllers.base()]
    return [Branch(c) for c in held] + [learners.get(name).evaluation_branch(policy, cfg, args[name], bank, num_envs)
                                        for name, cfg in baselines.items()]


def make_rollout(env, policy, config: EFNConfig, num_envs: int, num_steps: int, *,
                 baselines: dict | None = None, retrieval_temperature: float | None = None,
                 relation_token: Callable | None = None):
    """``rollout(bank, efn_params, baseline_args, method, rng) -> Episodes`` (recorded, ``info``: EvalInfo
    [T, E]), jitted once for every method. ``config``: the main checkpoint's (its retrieval settings serve kNN-RAG
    too); ``baselines``: {name: config} of the baselines it holds (``baseline_args`` gives their arrays). Pass
    ``bank`` with ``vol=None`` (``with_vol(bank, None)``) so that banks under different caps share the compiled
    program. ``relation_token`` (the spec's): ``EvalInfo.relation`` compares the retrieved step's relation to the
    target with the current one (``controllers.with_relation``)."""
    configs = {name: (baselines or {})[name] for name in BASELINES if name in (baselines or {})}

    def rollout(bank, efn_params, args, method, rng):
        branches = _branches(env, policy, config, configs, bank, efn_params, args, num_envs, retrieval_temperature)
        control, prepare, memory = controllers.switch_branches(branches, method)
        if relation_token is not None:
            control = controllers.with_relation(control, bank, relation_token)
        return run_episodes(env, policy, control, memory, num_envs, num_steps, rng, record=True, prepare=prepare)

    return jax.jit(rollout)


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
    retrieval: dict | None = None  # sums over the scored decisions that retrieved a row (``retrieval_sums``)

    @property
    def waves(self) -> int:
        """Scored waves."""
        return sum(not c.get("warmup", False) for c in self.curve)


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


def _curve_point(wave: int, warmup: bool, stored: int, finished, success, offered, admitted) -> dict:
    n = int(finished.sum())
    return dict(wave=wave, warmup=warmup, stored_rollouts=stored, episodes=n,
                success=100.0 * float(np.sum(success & finished)) / max(n, 1), offered=int(np.sum(offered)),
                admitted=int(np.sum(admitted)))


class Evaluator:
    """Holds one suite's jitted rollout (every method) and growth functions."""

    def __init__(self, env, policy, config: EFNConfig, efn_params, num_envs: int, num_steps: int, *,
                 baselines: dict | None = None, retrieval_temperature: float | None = None,
                 relation_token: Callable | None = None):
        """``config``/``efn_params``: the main (EFN) checkpoint (its retrieval settings serve kNN-RAG too);
        ``baselines``: {name in BASELINES: ``Baseline``}. Every parameter set is an argument of the compiled
        rollout, not a constant baked into it: assign new ones to ``efn_params`` and ``baselines`` freely."""
        baselines = dict(baselines or {})
        unknown = set(baselines) - set(BASELINES)
        if unknown:
            raise ValueError(f"unknown baseline(s) {sorted(unknown)}; valid: {', '.join(BASELINES)}")
        self.env, self.policy, self.config = env, policy, config
        self.efn_params, self.baselines = efn_params, baselines
        self.num_envs, self.num_steps = int(num_envs), int(num_steps)
        held = [b for b in BASELINES if b in baselines]
        self.branch = dict(BRANCH, **{name: len(BRANCH) + i for i, name in enumerate(held)})
        self.rollout = make_rollout(env, policy, config, self.num_envs, self.num_steps,
                                    baselines={name: baselines[name].config for name in held},
                                    retrieval_temperature=retrieval_temperature, relation_token=relation_token)
        self._grow: dict = {}

    @property
    def baseline_args(self) -> dict:
        """The baselines' arrays as ``rollout`` takes them (``baseline_args``)."""
        return baseline_args(self.baselines)

    def grow_fn(self, admit: str, detector: str, threshold: float):
        key = (admit, detector, float(threshold))
        if key not in self._grow:
            self._grow[key] = make_grow(self.policy, admit, detector, threshold)
        return self._grow[key]

    def run(self, method: str, bank: ExperienceBank, rng, *, task_ids, episodes_per_task: int,
            vol: int | None = None, admit: str = "success",
            detector: str = "env", threshold: float = DEFAULT_SIMILARITY_THRESHOLD, min_waves: int = 1,
            max_waves: int | None = None, warmup_waves: int = 0, keep_first_wave: bool = False,
            on_wave: Callable | None = None, grow: bool | None = None, row_task=None) -> MethodRun:
        """Waves until every task in ``task_ids`` has ``episodes_per_task`` finished episodes (and at least
        ``min_waves``). Retrieval-based methods (``GROWS``) grow a copy of ``bank`` under ``vol`` after each
        wave (unless ``grow`` is False); the others leave it alone. ``warmup_waves`` (growth methods only) first
        run that many unscored waves that only grow the bank (their own key stream), so the scored waves start from
        a bank filled towards ``vol``. ``on_wave(curve_point)`` is called after each wave (warm-up ones included).
        ``row_task``: the true task of each row's content, for the retrieval report (``retrieval_sums``)."""
        if method not in BRANCH and method not in BASELINES:
            raise ValueError(f"unknown method {method!r}; use one of {tuple(BRANCH) + BASELINES}")
        if method not in self.branch:
            raise ValueError(f"{method} needs an Evaluator built with its checkpoint (baselines={{{method!r}: ...}})")
        if method in (MAIN, CURRENT_FRAME) and not self.config.method.use_retrieval:
            raise ValueError(f"{method} needs a main checkpoint whose policy retrieves (config {self.config.name!r} "
                             f"trains {self.config.method.learner!r})")
        t0 = time.time()
        grows = method in GROWS if grow is None else bool(grow)
        waves = _Waves(self, method, bank, vol, self.grow_fn(admit, detector, threshold) if grows else None,
                       None if grows else row_task, on_wave)
        for w in range(int(warmup_waves) if grows else 0):
            waves.step(wave_key(rng, w, warmup=True), w, warmup=True)
        result = waves.scored(rng, [int(t) for t in task_ids], episodes_per_task, min_waves, max_waves,
                              keep_first_wave)
        result.wall_s = time.time() - t0
        return result


class _Waves:
    """One method's waves over its live bank (``Evaluator.run``): the bank it reads (a copy it grows, for a method
    that grows one), the growth curve and the sums of what its scored decisions retrieved."""

    def __init__(self, evaluator: Evaluator, method: str, bank, vol, grow_fn, row_task, on_wave):
        self.evaluator, self.method, self.grow_fn, self.row_task, self.on_wave = evaluator, method, grow_fn, row_task, \
            on_wave
        self.live = with_vol(jax.tree.map(jnp.copy, bank), vol) if grow_fn else with_vol(bank, None)
        self.index = jnp.int32(evaluator.branch[method])
        self.curve: list = []
        self.quality: dict = {}

    def step(self, key, wave: int, warmup: bool = False):
        """One wave on the live bank, then its growth and its point of the curve; returns its episodes."""
        ev, none = self.evaluator, np.zeros(self.evaluator.num_envs, bool)
        stored = int(bank_lib.num_rollouts(self.live))
        eps = ev.rollout(with_vol(self.live, None), ev.efn_params, ev.baseline_args, self.index, key)
        if not warmup and self.method in RETRIEVES:
            for name, value in retrieval_sums(self.live, eps, self.row_task).items():
                self.quality[name] = self.quality.get(name, 0.0) + value
        offered = admitted = none
        if self.grow_fn is not None:  # grow_fn donates the bank it is given
            self.live, offered, admitted, _ = self.grow_fn(self.live, eps)
            offered, admitted = np.asarray(offered), np.asarray(admitted)
        self.curve.append(_curve_point(wave, warmup, stored, np.asarray(eps.finished), np.asarray(eps.success),
                                       offered, admitted))
        if self.on_wave is not None:
            self.on_wave(self.curve[-1])
        return eps

    def scored(self, rng, task_ids: list, episodes_per_task: int, min_waves: int, max_waves: int | None,
               keep_first_wave: bool) -> MethodRun:
        """The scored waves, until every task has ``episodes_per_task`` finished episodes (and at least the planned
        waves), at most ``max_waves``; the first wave's episodes and bank kept where ``keep_first_wave``."""
        planned = planned_waves(episodes_per_task, len(task_ids), self.evaluator.num_envs, min_waves)
        max_waves = max_waves or 4 * planned + 8
        out = dict(success=[], steps=[], finished=[], task_id=[])
        first = first_bank = None
        counts = np.zeros(len(task_ids), int)
        wave = 0
        while wave < max_waves and (wave < planned or counts.min() < episodes_per_task):
            if keep_first_wave and wave == 0:  # the bank the first scored wave retrieves from (before growth)
                first_bank = jax.tree.map(jnp.copy, self.live) if self.grow_fn else self.live
            eps = self.step(wave_key(rng, wave), wave)
            if keep_first_wave and wave == 0:
                first = eps
            host = {k: np.asarray(getattr(eps, k)) for k in out}
            for k in out:
                out[k].append(host[k])
            counts += np.array([np.sum(host["finished"] & (host["task_id"] == t)) for t in task_ids])
            wave += 1
        return MethodRun(**{k: np.concatenate(v) for k, v in out.items()}, curve=self.curve, first_wave=first,
                         first_bank=first_bank, bank=self.live if self.grow_fn else None,
                         retrieval=self.quality or None)
