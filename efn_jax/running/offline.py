"""The offline bank a training run starts from (App. C.1): what it is collected from (its origin), where it lives,
whether the one on disk can be reused, and its collection with a progress bar.

    bank_dir = offline.default_dir(run_dir)                     # <run_dir>/bank
    plan = plan_bank(config, spec)                              # what it holds (efn_jax.memory.plan)
    reuse = offline.check(config, spec, bank_dir, plan)         # refuses a foreign or mismatched bank, or one that
    bank, bank_dir = offline.prepare(config, spec, bank_dir, reuse, plan=plan)   # cannot fit; then loads or collects
    bank, bank_dir = offline.offline_bank(config, spec, bank_dir)   # the two at once, the plan computed there

A bank directory holds ``efn_jax.memory.bank_io``'s layout and ``origin.json`` (``bank_origin``), written together into
a temporary directory that is renamed into place: an interrupted collection or save leaves no bank behind.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp

from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.learning import controllers
from efn_jax.memory import bank as bank_lib
from efn_jax.memory import bank_io, demos
from efn_jax.memory.collect import append_episodes, run_episodes_chunked
from efn_jax.memory.plan import BankPlan, plan_bank
from efn_jax.retrieval.retrieval import retrievable_rows
from efn_jax.running import footprint, rundir
from efn_jax.running.chunks import divisors_up_to

ORIGIN_FILE = "origin.json"  # beside the bank's own files: what it was collected from (bank_origin)
OFFLINE_STREAM = 10_000  # the seed offset of the offline bank's keys
PROGRESS_CHUNKS = 10  # a base-rollout collection reports its progress about this many times


def bank_origin(config: EFNConfig, spec) -> dict:
    """What decides an offline bank's contents: the spec's identity, the shapes, the rollouts per task, the
    admission rule and the seed."""
    b = config.bank
    source = {} if b.source == "base" else dict(source=b.source, demo_levels=list(b.demo_levels),
                                                 grow_room=b.grow_cap if b.grow else 0)
    return json.loads(json.dumps(dict(spec.identity, shapes=dataclasses.asdict(config.shapes),
                                      rollouts=b.rollouts_per_task, admission=b.admission, seed=config.train.seed,
                                      **source)))


def bank_fingerprint(config: EFNConfig, spec) -> str:
    """``bank_origin``, hashed: the name of a shared bank directory (``shared_dir``)."""
    return hashlib.sha1(json.dumps(bank_origin(config, spec), sort_keys=True).encode()).hexdigest()[:10]


def default_dir(run_dir: str) -> str:
    """Where a training run keeps its offline bank unless told otherwise: inside its run directory."""
    return os.path.join(run_dir, rundir.BANK)


def shared_dir(config: EFNConfig, spec, root: str = os.path.join("runs", "banks")) -> str:
    """``root/<spec name>-<bank_fingerprint>``: a bank directory of its own per origin, for callers that share one
    root between runs (the benchmarks, an evaluation's fresh bank)."""
    return os.path.join(root, f"{spec.name}-{bank_fingerprint(config, spec)}")


def require_candidates(config: EFNConfig, bank, where: str) -> None:
    """EFN learns only from steps that retrieved a bank row with a successor; a bank without one would train on
    fully masked batches and finish having learned nothing."""
    if config.method.use_retrieval and not bool(retrievable_rows(bank).any()):
        raise UsageError(f"the offline bank {where!r} holds no step with a successor (admission "
                         f"{config.bank.admission!r}, {config.bank.rollouts_per_task} rollouts per task): "
                         "retrieval would never find a candidate; use admission 'all' or more rollouts per task")


def _read_origin(bank_dir: str) -> dict | None:
    """The bank's recorded origin, or None for a bank saved without one (``bank_io.save`` by hand)."""
    path = os.path.join(bank_dir, ORIGIN_FILE)
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UsageError(f"{path!r} cannot be read ({e}); remove the bank directory to collect it again") from None


def check(config: EFNConfig, spec, bank_dir: str, plan: BankPlan | None = None) -> bool:
    """Whether ``bank_dir`` holds this config's and spec's bank to reuse (True) or one must be collected there
    (False); refuses, in one line and before anything is built, a bank of another origin, a non-empty directory
    holding no bank, and a collection of the wrong shapes or that cannot fit in memory (that of ``plan``, default
    ``plan_bank``)."""
    if os.path.exists(os.path.join(bank_dir, bank_io.META_FILE)):
        saved, origin = _read_origin(bank_dir), bank_origin(config, spec)
        if saved is not None and saved != origin:
            differ = sorted(k for k in set(saved) | set(origin) if saved.get(k) != origin.get(k))
            raise UsageError(f"bank at {bank_dir!r} was collected with other {', '.join(differ)} ("
                             + ", ".join(f"{k} {saved.get(k)!r}, not {origin.get(k)!r}" for k in differ)
                             + "); pass another --bank_dir")
        return True
    if os.path.isdir(bank_dir) and any(not e.startswith(".") for e in os.listdir(bank_dir)):
        raise UsageError(f"bank directory {bank_dir!r} exists but holds no bank (no meta.json); pass another "
                         "--bank_dir")
    if os.path.exists(bank_dir) and not os.path.isdir(bank_dir):
        raise UsageError(f"bank directory {bank_dir!r} is a file; pass another --bank_dir")
    spec.check_shapes(config, f"config {config.name!r}")
    footprint.check_bank_fits(config, spec, plan=plan)
    return False


def load(config: EFNConfig, bank_dir: str):
    """The bank saved at ``bank_dir``, checked against the config's shapes (one-line errors)."""
    try:
        bank = bank_io.load(bank_dir)
    except bank_io.BankFormatError as e:
        raise UsageError(f"bank at {bank_dir!r} cannot be used: {e}; remove it to collect it again") from None
    s = config.shapes
    if (bank.token_shape, bank.action_shape, bank.instruction_dim) != (s.token_shape, s.action_shape,
                                                                         s.instruction_dim):
        raise UsageError(f"bank at {bank_dir!r} was built for tokens {bank.token_shape}, actions "
                         f"{bank.action_shape}, instructions {bank.instruction_dim}; this config needs "
                         f"{s.token_shape}, {s.action_shape}, {s.instruction_dim}")
    return bank


def _bar(total: int, unit: str, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, dynamic_ncols=True, desc=desc, file=sys.stderr, leave=False)


def collect(config: EFNConfig, spec, plan: BankPlan | None = None, progress: bool = True):
    """(bank, base success rate) of the bank ``plan`` (default: ``plan_bank``) holds: ``bank.rollouts_per_task``
    rollouts of the frozen base policy per task (App. C.1) and deployment site (on average: tasks and sites are drawn
    per episode), those ``bank.admission`` admits stored, one slot each (the bank is never full). With
    ``bank.source="demos"`` the spec's site demonstrations instead (``efn_jax.memory.demos``: ``bank.demo_levels``
    per task, by site), with free slots for the policy's own successes when the bank grows in training (the success
    rate is then the demonstrations', 1). ``progress``: a progress bar (the decisions collected, or the
    demonstrations stored) on stderr."""
    plan = plan_bank(config, spec) if plan is None else plan
    footprint.check_bank_fits(config, spec, plan=plan)
    seed = config.train.seed + OFFLINE_STREAM
    if plan.demos is not None:
        bar = _bar(plan.rollouts, "demo", "bank: demonstrations") if progress else None
        try:
            return demos.bank(spec, plan.demos, seed, room=plan.room, bar=bar), 1.0
        finally:
            if bar is not None:
                bar.close()
    n = plan.rollouts
    env, policy, s = spec.make_env(n), spec.policy, config.shapes
    chunk = divisors_up_to(spec.horizon, -(-spec.horizon // PROGRESS_CHUNKS))
    bar = _bar(spec.horizon, "decision", f"bank: {n} base rollouts") if progress else None
    try:
        episodes = run_episodes_chunked(env, policy, controllers.base(), (), n, spec.horizon, jax.random.key(seed),
                                        chunk, on_chunk=None if bar is None else bar.update)
    finally:
        if bar is not None:
            bar.close()
    admit = episodes.finished
    if config.bank.admission == "success":
        admit = admit & episodes.success
    elif config.bank.admission == "success_near":
        admit = admit & (episodes.success | episodes.near_success())
    bank = bank_lib.create(n * spec.horizon, s.token_shape, s.action_shape, s.instruction_dim, n,
                           num_tasks=spec.num_task_ids, seed=config.train.seed)
    bank = jax.jit(append_episodes, static_argnums=2)(bank, episodes, policy, admit)
    return bank, float(jnp.mean(episodes.success))


def offline_bank(config: EFNConfig, spec, bank_dir: str | None = None, *, write: bool = True,
                 log: Callable = print, interrupts=None, plan: BankPlan | None = None):
    """(bank, its directory): loaded from ``bank_dir`` when it holds the bank this config and spec collect (its
    ``origin.json``), else collected and saved there with its origin (unless ``write`` is False: the processes
    other than 0 of a multi-host run build the same bank and do not save it). ``bank_dir`` defaults to
    ``shared_dir``. A bank of another origin there is refused. ``interrupts`` (``efn_jax.running.interrupts``): a signal
    that ends the run while the bank is saved removes the half-written copy. ``plan``: the bank's ``BankPlan``
    (default: ``plan_bank``)."""
    bank_dir = bank_dir or shared_dir(config, spec)
    return prepare(config, spec, bank_dir, check(config, spec, bank_dir, plan), write=write, log=log,
                   interrupts=interrupts, plan=plan)


def prepare(config: EFNConfig, spec, bank_dir: str, reuse: bool, *, write: bool = True, log: Callable = print,
            interrupts=None, plan: BankPlan | None = None):
    """(bank, its directory) once ``check`` has passed and said whether to ``reuse`` the bank ``bank_dir`` holds:
    that bank, or one collected as ``plan`` says (default: ``plan_bank``) and saved there (``offline_bank``'s
    ``write`` and ``interrupts``)."""
    if reuse:
        bank = load(config, bank_dir)
        log(f"bank: reusing {bank_dir} ({int(bank_lib.num_rollouts(bank))} rollouts, "
            f"{int(bank_lib.num_rows(bank))} steps)")
    else:
        plan = plan_bank(config, spec) if plan is None else plan
        what = "site demonstrations" if plan.demos is not None else f"{plan.rollouts} base rollouts"
        log(f"bank: collecting {what} of up to {spec.horizon} decisions into {bank_dir} (the first steps include "
            "compilation)")
        t0 = time.time()
        bank, rate = collect(config, spec, plan)
        if write:
            save(bank, bank_dir, bank_origin(config, spec), interrupts)
        if plan.demos is not None:
            log(f"bank: built {bank_dir} from {int(bank_lib.num_rollouts(bank))} site demonstrations "
                f"({int(bank_lib.num_rows(bank))} steps, levels {config.bank.demo_levels} per task by site) in "
                f"{time.time() - t0:.0f}s")
        else:
            log(f"bank: built {bank_dir} from {plan.rollouts} base rollouts (base success {100 * rate:.1f}%, "
                f"{int(bank_lib.num_rows(bank))} steps) in {time.time() - t0:.0f}s")
    require_candidates(config, bank, bank_dir)
    return bank, bank_dir


def save(bank, bank_dir: str, origin: dict | None, interrupts=None) -> None:
    """``bank_io.save`` with ``origin.json`` in the same atomic rename; a run that ends on a signal meanwhile
    removes the temporary copy (``interrupts.cleanup``)."""
    extra = {ORIGIN_FILE: origin} if origin is not None else {}
    if interrupts is None:
        bank_io.save(bank, bank_dir, extra=extra)
        return
    with interrupts.cleanup(lambda: bank_io.remove_temporaries(bank_dir)):
        bank_io.save(bank, bank_dir, extra=extra)
