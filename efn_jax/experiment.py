"""The training pipeline a user calls from Python: the offline bank, residual SAC training, the final evaluation,
and the run directory they write (``train.py`` is a thin command line over it).

    import envs
    from efn_jax import config, experiment

    spec = envs.spec("spatial")                              # or an EnvSpec for your own env and base policy
    result = experiment.train(config.get_preset("default"), spec, "runs/spatial")
    result.eval["efn"]["success"], result.policy_dir          # the exported policy eval.py / load_policy read

An ``EnvSpec`` is everything the pipeline needs from an env family: a factory of batched auto-resetting envs
(brax-style, ``reset`` takes one key, ``obs`` are the frozen tokens, ``info`` holds ``task_id``,
``last_success``, ``last_steps``), the frozen base policy (``efn_jax.interface.BasePolicy``), the horizon and the
task ids. The library never imports ``envs``; the MJX suites build their spec with ``envs.spec``.

A run directory holds config.json (the config and the spec's identity, written first), metrics.jsonl, tb/
(TensorBoard), checkpoints/ (orbax, the whole training state for an exact resume), eval.json (EFN against the
frozen base policy) and policy/ (the exported policy, ``efn_jax.checkpoint.load_policy``). Every learner of
``config.method.learner`` goes through the same pipeline; GC-TTT's exported bank is its replay D (the offline bank
and rollouts of the pre-trained policy, ``learners.gcttt.replay_bank``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax import bank as bank_lib
from efn_jax import bank_io
from efn_jax import checkpoint, controllers, demos, learners
from efn_jax import config as config_lib
from efn_jax import residual as residual_lib
from efn_jax.collect import append_episodes, run_episodes
from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.interface import EnvSpec
from efn_jax.metrics import gap_outside_intervals, summarize
from efn_jax.parallel import ParallelTrainer
from efn_jax.retrieval import retrievable_rows
from efn_jax.runs import read_run_config
from efn_jax.sharding import choose_bank_placement, device_name, make_mesh, tree_nbytes

LOSS_METRICS = ("critic_loss", "actor_loss", "alpha_loss", "mean_q", "entropy", "reward_train")
RESUME_MAY_CHANGE = ("total_steps", "bank_placement", "bank_replicate_fraction")  # length and bank placement
# seed offsets of the keys of the offline bank, the final evaluation and GC-TTT's replay D
OFFLINE_STREAM, EVAL_STREAM = 10_000, 20_000



@dataclasses.dataclass
class TrainResult:
    status: str  # "done", "interrupted" or "nonfinite" (a loss became NaN/inf; the last state is checkpointed)
    epoch: int
    env_steps: int
    eval: dict | None = None  # the final evaluation (process 0 of a finished run)
    policy_dir: str | None = None
    message: str = ""


# ----------------------------------------------------------------------------------------------- checks
def require_candidates(config: EFNConfig, bank, where: str) -> None:
    """EFN learns only from steps that retrieved a bank row with a successor; a bank without one would train on
    fully masked batches and finish having learned nothing."""
    if config.method.use_retrieval and not bool(retrievable_rows(bank).any()):
        raise UsageError(f"the offline bank {where!r} holds no step with a successor (admission "
                              f"{config.bank.admission!r}, {config.bank.rollouts_per_task} rollouts per task): "
                              "retrieval would never find a candidate; use admission 'all' or more rollouts per task")


# ----------------------------------------------------------------------------------------------- offline bank
ORIGIN_FILE = "origin.json"  # beside the bank's own files: what it was collected from (bank_origin)
GROWN_BANK = "grown_bank"  # in the run directory: the training bank grown with the policy's successes (bank.grow)


def bank_origin(config: EFNConfig, spec: EnvSpec) -> dict:
    """What decides an offline bank's contents: the spec's identity, the shapes, the rollouts per task, the
    admission rule and the seed."""
    b = config.bank
    source = {} if b.source == "base" else dict(source=b.source, demo_levels=list(b.demo_levels),
                                                 grow_room=b.grow_cap if b.grow else 0)
    return json.loads(json.dumps(dict(spec.identity, shapes=dataclasses.asdict(config.shapes),
                                      rollouts=b.rollouts_per_task, admission=b.admission, seed=config.train.seed,
                                      **source)))


def bank_fingerprint(config: EFNConfig, spec: EnvSpec) -> str:
    """``bank_origin``, hashed: the default bank directory's name."""
    return hashlib.sha1(json.dumps(bank_origin(config, spec), sort_keys=True).encode()).hexdigest()[:10]


def offline_bank_bytes(config: EFNConfig, spec: EnvSpec) -> dict:
    """The device memory ``collect_offline_bank`` needs, by arithmetic (nothing is built): ``bank``, the bytes of
    the bank it creates (``bank.estimate_bytes``); ``recorded``, the bytes of the rollouts it records at once
    ([n, horizon, L, C] float32 tokens and two [n, horizon, T_a, D_a] latent actions: the base policy's ``n``
    rollouts, or one wave of demonstrations); ``peak``, what is held at once: for base rollouts the recorded
    rollouts and the bank twice (``append_episodes`` fills a copy of the empty bank), at least the recorded frames
    twice while they are collected (stacked by the scan, then transposed); for demonstrations the bank (filled in
    place) and three waves (the last one's, and the next one's stacked and transposed). The envs' own state comes
    on top."""
    b, s, horizon = config.bank, config.shapes, spec.horizon
    if b.source == "demos":
        need, room = demos.training_plan(spec, b)
        total = sum(need.values())
        slots = max(total + room, 1)
        envs_at_once = 0 if total == 0 else demos.wave_size(need)
        rollouts = total
    else:
        slots = envs_at_once = rollouts = b.rollouts_per_task * len(spec.task_ids) * spec.num_sites
    bank = bank_lib.estimate_bytes(slots * horizon, s.token_shape, s.action_shape, s.instruction_dim, slots,
                                   num_tasks=spec.num_task_ids)
    per_step = 4 * (s.num_tokens * s.token_dim + 2 * s.action_tokens * s.action_dim)  # float32 frames, a0, a
    recorded = envs_at_once * horizon * per_step
    peak = bank + 3 * recorded if b.source == "demos" else max(recorded + 2 * bank, 2 * recorded)
    return dict(bank=bank, recorded=recorded, peak=peak, rollouts=rollouts, slots=slots, rows=slots * horizon)


def available_memory(device=None) -> tuple[int | None, str]:
    """(bytes free for new arrays on ``device`` (default: the first local device, where the offline bank is
    built), what they are): the allocator's limit less what is in use on a GPU or TPU, the host's available
    memory (MemAvailable) on the CPU; None where neither is known."""
    device = device or jax.local_devices()[0]
    try:
        stats = device.memory_stats() or {}
    except Exception:  # backends without memory statistics
        stats = {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"{device.device_kind} memory"
    if device.platform == "cpu":
        try:
            with open("/proc/meminfo") as f:
                info = {k: v for k, _, v in (line.partition(":") for line in f)}
            return int(info["MemAvailable"].split()[0]) * 1024, "host memory (CPU)"
        except (OSError, KeyError, ValueError):
            try:
                return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"), "host memory (CPU)"
            except (OSError, ValueError):
                return None, "host memory (CPU)"
    return None, f"{device.device_kind} memory"


def check_bank_fits(config: EFNConfig, spec: EnvSpec, available: int | None = None) -> None:
    """Refuses, in one line and before anything is built, an offline bank whose collection needs more memory than
    ``available`` bytes (default: ``available_memory()``; not checked where unknown): its size, the memory there
    is, and how to shrink it."""
    where = "memory"
    if available is None:
        available, where = available_memory()
        if available is None:
            return
    need = offline_bank_bytes(config, spec)
    if need["peak"] <= available:
        return
    gb = lambda x: f"{x / 1e9:.1f} GB" if x >= 1e8 else f"{x / 1e6:.1f} MB"
    b = config.bank
    if b.source == "demos":
        what = f"{need['rollouts']:,} site demonstrations"
        shrink = ("smaller demonstration counts (--site_demos N, --set bank.demo_levels=...), a smaller "
                  "bank.grow_cap, fewer tasks or sites (--tasks, --sites)")
    else:
        what = (f"{need['rollouts']:,} base rollouts ({b.rollouts_per_task} per task x {len(spec.task_ids)} tasks"
                + (f" x {spec.num_sites} sites)" if spec.num_sites > 1 else ")"))
        # the largest count that leaves a fifth of the memory to the envs and the rest (the need is ~linear in it)
        peak = lambda r: offline_bank_bytes(config.replace(bank=dict(rollouts_per_task=r)), spec)["peak"]
        fits = min(b.rollouts_per_task - 1, int(b.rollouts_per_task * FIT_FRACTION * available // need["peak"]))
        while fits >= 1 and peak(fits) > FIT_FRACTION * available:
            fits -= 1
        shrink = (f"--set bank.rollouts_per_task={fits} (now {b.rollouts_per_task})" if fits >= 1 else
                  "fewer than 1 rollout per task (none fits)") + ", fewer tasks or sites (--tasks, --sites)"
    raise UsageError(f"the offline bank does not fit: {what} of {spec.horizon} steps make a {gb(need['bank'])} "
                     f"bank ({need['rows']:,} rows) and need {gb(need['peak'])} at once while collected, but "
                     f"{gb(available)} of {where} is available; shrink it with {shrink}, or a shorter horizon")


FIT_FRACTION = 0.8  # the share of the available memory a suggested smaller bank may take


def collect_offline_bank(config: EFNConfig, spec: EnvSpec, log: Callable = print):
    """(bank, base success rate): ``bank.rollouts_per_task`` rollouts of the frozen base policy per task (App. C.1)
    and deployment site (on average: tasks and sites are drawn per episode), those ``bank.admission`` admits
    stored, one slot each (the bank is never full). With ``bank.source="demos"`` the spec's site demonstrations
    instead (``efn_jax.demos``: ``bank.demo_levels`` per task, by site), with free slots for the policy's own
    successes when the bank grows in training (the success rate is then the demonstrations', 1)."""
    check_bank_fits(config, spec)
    if config.bank.source == "demos":
        need, room = demos.training_plan(spec, config.bank)
        bank = demos.bank(spec, need, config.train.seed + OFFLINE_STREAM, room=room, log=log)
        return bank, 1.0
    n = config.bank.rollouts_per_task * len(spec.task_ids) * spec.num_sites
    env, policy, s = spec.make_env(n), spec.policy, config.shapes
    episodes = jax.jit(lambda rng: run_episodes(env, policy, controllers.base(), (), n, spec.horizon, rng))(
        jax.random.key(config.train.seed + OFFLINE_STREAM))
    admit = episodes.finished
    if config.bank.admission == "success":
        admit = admit & episodes.success
    elif config.bank.admission == "success_near":
        admit = admit & (episodes.success | episodes.near_success())
    bank = bank_lib.create(n * spec.horizon, s.token_shape, s.action_shape, s.instruction_dim, n,
                           num_tasks=spec.num_task_ids, seed=config.train.seed)
    bank = jax.jit(append_episodes, static_argnums=2)(bank, episodes, policy, admit)
    return bank, float(jnp.mean(episodes.success))


def offline_bank(config: EFNConfig, spec: EnvSpec, bank_dir: str | None = None, *, write: bool = True,
                 log: Callable = print):
    """(bank, its directory): loaded from ``bank_dir`` when it holds the bank this config and spec collect (its
    ``origin.json``, ``bank_origin``), else collected once and saved there (unless ``write`` is False: the processes
    other than 0 of a multi-host run build the same bank and do not save it). ``bank_dir`` defaults to
    ``runs/banks/<spec name>-<bank_fingerprint>``. A bank of another origin there is refused."""
    explicit = bank_dir is not None
    bank_dir = bank_dir or os.path.join("runs", "banks", f"{spec.name}-{bank_fingerprint(config, spec)}")
    s, origin = config.shapes, bank_origin(config, spec)
    if os.path.exists(os.path.join(bank_dir, "meta.json")):
        saved = _read_origin(bank_dir)
        if saved is not None and saved != origin:
            differ = sorted(k for k in set(saved) | set(origin) if saved.get(k) != origin.get(k))
            raise UsageError(f"bank at {bank_dir!r} was collected with other {', '.join(differ)} ("
                             + ", ".join(f"{k} {saved.get(k)!r}, not {origin.get(k)!r}" for k in differ)
                             + "); pass another bank directory")
        try:
            bank = bank_io.load(bank_dir)
        except bank_io.BankFormatError as e:
            raise UsageError(f"bank at {bank_dir!r} cannot be used: {e}") from None
        if (bank.token_shape, bank.action_shape, bank.instruction_dim) != (s.token_shape, s.action_shape,
                                                                             s.instruction_dim):
            raise UsageError(f"bank at {bank_dir!r} was built for tokens {bank.token_shape}, actions "
                                  f"{bank.action_shape}, instructions {bank.instruction_dim}; this config needs "
                                  f"{s.token_shape}, {s.action_shape}, {s.instruction_dim}")
        log(f"bank: reusing {bank_dir} ({int(bank_lib.num_rollouts(bank))} rollouts, "
            f"{int(bank_lib.num_rows(bank))} steps)")
    else:
        if explicit and os.path.exists(bank_dir) and os.listdir(bank_dir):
            raise UsageError(f"bank directory {bank_dir!r} exists but holds no bank (no meta.json)")
        spec.check_shapes(config, f"config {config.name!r}")
        t0 = time.time()
        bank, rate = collect_offline_bank(config, spec, log)
        if write:
            bank_io.save(bank, bank_dir)
            with open(os.path.join(bank_dir, ORIGIN_FILE), "w") as f:
                json.dump(origin, f, indent=1, sort_keys=True)
        if config.bank.source == "demos":
            log(f"bank: built {bank_dir} from {int(bank_lib.num_rollouts(bank))} site demonstrations "
                f"({int(bank_lib.num_rows(bank))} steps, levels {config.bank.demo_levels} per task by site) in "
                f"{time.time() - t0:.0f}s")
        else:
            episodes = config.bank.rollouts_per_task * len(spec.task_ids) * spec.num_sites
            log(f"bank: built {bank_dir} from {episodes} base rollouts (base success {100 * rate:.1f}%, "
                f"{int(bank_lib.num_rows(bank))} steps) in {time.time() - t0:.0f}s")
    require_candidates(config, bank, bank_dir)
    return bank, bank_dir


def _read_origin(bank_dir: str) -> dict | None:
    """The bank's recorded origin, or None for a bank saved without one (``bank_io.save`` by hand)."""
    try:
        with open(os.path.join(bank_dir, ORIGIN_FILE)) as f:
            return json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise UsageError(f"{os.path.join(bank_dir, ORIGIN_FILE)!r} cannot be read ({e})") from None


# ----------------------------------------------------------------------------------------------- evaluation
def final_evaluation(config: EFNConfig, spec: EnvSpec, bank, params, episodes: int, seed: int) -> dict:
    """The trained policy (frozen, deterministic: EFN, or ResAct for a policy without retrieval) and the frozen
    base policy on the same reset keys, one episode per env; one compiled rollout serves both."""
    env = spec.make_env(episodes)
    memory = controllers.initial_memory(config, episodes)

    def rollout(params, bank, rng, index):
        control = controllers.switch([controllers.base(), learners.frozen(spec.policy, config, params, bank)],
                                     index)
        return run_episodes(env, spec.policy, control, memory, episodes, spec.horizon, rng, record=False)

    run = jax.jit(rollout)
    rng = jax.random.key(seed + EVAL_STREAM)
    results = {}
    for name, index in (("efn", 1), ("base", 0)):
        eps = run(params, bank, rng, jnp.int32(index))
        results[name] = summarize(eps.success, eps.steps, eps.finished)
    results["efn_beats_base"] = gap_outside_intervals(results["efn"], results["base"])
    return results


# ----------------------------------------------------------------------------------------------- run directory
def _check_resumable(saved: dict, config: EFNConfig, spec: EnvSpec, run_dir: str) -> None:
    """A resumed run must match the saved one in everything but its length (``total_steps``) and where its bank
    lives (fields added since the run was saved take their defaults)."""
    saved_groups = saved["config"].get("train", {}).get("groups", 1)
    if saved_groups != config.train.groups:
        raise UsageError(f"resume: the run in {run_dir!r} trained {saved_groups} data-parallel group(s); use "
                              f"{saved_groups} groups (on any number of devices that divides it)")
    def strip(c):  # the run's length and bank placement, and a residual scale derived at start (see ``derive``)
        network = {k: v for k, v in c["network"].items()
                   if not (k == "residual_scale" and c["network"].get("residual_control") is not None)}
        return {**c, "network": network, "train": {k: v for k, v in c["train"].items() if k not in RESUME_MAY_CHANGE}}

    try:
        saved_config = config_lib.to_dict(config_lib.from_dict(saved["config"]))
    except (TypeError, ValueError) as e:
        raise UsageError(f"resume: the saved config.json cannot be read ({e})") from None
    identity = {k: saved.get(k) for k in spec.identity}
    if identity != spec.identity:
        raise UsageError(f"resume: the run in {run_dir!r} was trained on {identity}, not {spec.identity}")
    if strip(saved_config) != strip(config_lib.to_dict(config)):
        raise UsageError(f"resume: the config differs from the run saved in {run_dir!r}; pass the same flags "
                              "(only the total steps may grow)")


def check_writable(path: str) -> None:
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, ".write-test")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"run directory {path!r} is not writable: {e.strerror}") from None


# ----------------------------------------------------------------------------------------------- training
class _Interrupted:
    """Ctrl-C sets a flag; the run saves a checkpoint at the end of the current epoch and returns."""

    def __init__(self):
        self.flag = False

    def __enter__(self):
        self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.flag:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        self.flag = True
        print("\ninterrupt: saving a checkpoint after this epoch (Ctrl-C again to abort)", file=sys.stderr)

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)


class _NullWriter:
    """Stands in for the TensorBoard writer on the processes other than 0 of a multi-host run."""

    def add_scalar(self, *args, **kwargs):
        pass

    def close(self):
        pass


def first_nonfinite(metrics: dict) -> str | None:
    return next((name for name in LOSS_METRICS if name in metrics and not math.isfinite(metrics[name])), None)


def derive_residual(config: EFNConfig, spec: EnvSpec, bank, log: Callable = print) -> EFNConfig:
    """``config`` with its latent residual scale derived from ``network.residual_control`` and the base policy's
    decoder at the offline bank's base actions (``residual.derive_scale``; at most 1,024 of them), logged."""
    if config.network.residual_control is None:
        return config
    rows = np.flatnonzero(np.asarray(bank.valid))[:DERIVE_ROWS]
    if len(rows) == 0:
        raise UsageError("the offline bank holds no step to measure the decoder's gain at; set "
                         "network.residual_control=none and network.residual_scale")
    derived, gain = residual_lib.derive_scale(config, spec.policy.decode, np.asarray(bank.actions)[rows])
    log(f"residual: +-{config.network.residual_control:g} control units = +-{derived.network.residual_scale:.4g} "
        f"latent units (the decoder moves the control {gain:.4g} per latent unit at the base actions)")
    return derived


DERIVE_ROWS = 1024


def make_trainer(config: EFNConfig, spec: EnvSpec, bank, num_devices: int = 1):
    """(ParallelTrainer over ``num_devices`` with ``config.train.groups`` groups, the bank placed for it)."""
    t = config.train
    if not spec.splits_into_groups and t.groups > 1:
        raise UsageError(f"{spec.name!r} trains one group on one device; got {t.groups} groups")
    if config.bank.grow and t.groups > 1:
        raise UsageError(f"a bank that grows in training (bank.grow) needs one data-parallel group; got {t.groups}")
    spec.check_shapes(config, f"config {config.name!r}")
    mesh = make_mesh(num_devices)
    try:
        placement = choose_bank_placement(bank, mesh, t.bank_placement, t.bank_replicate_fraction)
        trainer = ParallelTrainer(config, spec.make_env(t.num_envs // t.groups), spec.policy, mesh,
                                  bank_sharded=placement == "sharded", horizon=spec.horizon)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return trainer, trainer.place_bank(bank), placement


def jit_epoch(trainer):
    """The compiled training epoch: ``epoch_fn(carry, bank, steps_per_epoch)``. The carry is donated, so its
    replay buffer is updated in place."""
    return jax.jit(trainer.epoch, static_argnums=2, donate_argnums=0)


def train(config: EFNConfig, spec: EnvSpec, run_dir: str, *, bank_dir: str | None = None, resume: bool = False,
          max_minutes: float | None = None, num_devices: int = 1, command: str = "",
          log: Callable = print) -> TrainResult:
    """Trains EFN (or the ablation / baseline ``config.method`` names) on ``spec`` and writes the run directory.

    The offline bank comes from ``bank_dir`` (built there when missing); ``resume`` continues from the latest
    checkpoint in ``run_dir`` (same config and spec; only ``train.total_steps`` may grow); ``max_minutes`` stops
    training after that wall time (then checkpoints, evaluates and exports as usual). Ctrl-C checkpoints at the end
    of the epoch and returns ``status="interrupted"``; a non-finite loss checkpoints and returns "nonfinite"."""
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    main = jax.process_index() == 0  # multi-host: process 0 writes logs, evaluates and exports
    check_writable(run_dir)
    _write_run_config(config, spec, run_dir, resume, command, num_devices, main)
    t_start = time.time()
    bank, bank_dir = offline_bank(config, spec, bank_dir, write=main, log=log)
    wall = dict(bank_s=round(time.time() - t_start, 1))
    config = derive_residual(config, spec, bank, log)
    if main:  # the config as trained, with its derived residual scale
        _write_run_config(config, spec, run_dir, False, command, num_devices, main)
    trainer, train_bank, placement = make_trainer(config, spec, bank, num_devices)
    t = config.train
    if t.groups > 1:
        log(f"data parallel: {t.groups} groups of {t.num_envs // t.groups} envs (batch "
            f"{config.sac.batch_size // t.groups} each) on {num_devices} device(s); bank "
            f"{tree_nbytes(bank) / 2**20:.0f} MiB {placement}")
    steps_per_epoch, epoch_steps = t.steps_per_epoch, t.num_envs * t.steps_per_epoch
    epochs = max(1, math.ceil(t.total_steps / epoch_steps))
    ckpt_dir = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    carry = jax.jit(trainer.init)(trainer.replicate(jax.random.key(t.seed)), train_bank)
    epoch = 0
    if resume:
        epoch = checkpoint.latest_step(ckpt_dir)
        if epoch is None:
            raise UsageError(f"resume: no checkpoint under {ckpt_dir!r}")
        carry = checkpoint.restore_checkpoint(ckpt_dir, carry, epoch)
        log(f"resumed from epoch {epoch} ({int(carry.train.env_steps)} env steps)")
    epoch_fn = jit_epoch(trainer)
    grow_fn, grown_dir = None, os.path.join(run_dir, GROWN_BANK)
    if config.bank.grow:  # the policy's own successes join the bank between epochs; the bank is saved beside them
        first_own = int(bank.num_inserted)  # the offline bank's rollouts come first, the policy's own after
        grow_fn = jax.jit(lambda b, c: trainer.trainer.grow_bank(b, c, first_own), donate_argnums=(0, 1))
        if resume and os.path.exists(os.path.join(grown_dir, "meta.json")):
            train_bank = bank_io.load(grown_dir)
            log(f"resumed the grown bank ({int(bank_lib.num_rollouts(train_bank))} rollouts)")

    def save():
        checkpoint.save_checkpoint(ckpt_dir, epoch, carry)
        if grow_fn is not None and main:
            bank_io.save(jax.device_get(train_bank), grown_dir)

    writer = SummaryWriter(os.path.join(run_dir, "tb")) if main else _NullWriter()
    status, message = "done", ""
    bar = tqdm(total=epochs * epoch_steps, initial=epoch * epoch_steps, unit="step", unit_scale=True,
               dynamic_ncols=True, desc="train", disable=not main)
    started = time.time()
    with _Interrupted() as interrupted, open(os.path.join(run_dir, "metrics.jsonl") if main else os.devnull,
                                             "a") as metrics_log:
        while epoch < epochs:
            t0 = time.time()
            carry, metrics = epoch_fn(carry, train_bank, steps_per_epoch)
            m = {k: float(v) for k, v in metrics.items()}
            epoch += 1
            m.update(epoch=epoch, sps=epoch_steps / (time.time() - t0), wall=time.time())
            if grow_fn is not None:
                t_grow = time.time()
                train_bank, carry, admitted = grow_fn(train_bank, carry)
                m.update(bank_admitted=float(admitted), bank_rollouts=float(bank_lib.num_rollouts(train_bank)),
                         grow_s=time.time() - t_grow)
            metrics_log.write(json.dumps(m) + "\n")
            metrics_log.flush()
            for k, v in m.items():
                writer.add_scalar(k, v, int(m["env_steps"]))
            bar.update(epoch_steps)
            bar.set_postfix(sps=f"{m['sps']:.0f}", success=f"{m['success_rate']:.2f}", r=f"{m['reward_raw']:.3f}",
                            q=f"{m['mean_q']:.2f}")
            if main and epoch % t.log_every == 0:
                bar.write(f"epoch {epoch}/{epochs} steps {int(m['env_steps'])} sps {m['sps']:.0f} "
                          f"success {m['success_rate']:.3f} reward {m['reward_raw']:.4f} alpha {m['alpha']:.3g} "
                          f"critic {m['critic_loss']:.3g} residual {m['residual_norm']:.3f}"
                          + (f" bank {int(m['bank_rollouts'])} (+{int(m['bank_admitted'])})" if grow_fn else ""))
            bad = first_nonfinite(m)
            if bad is not None or interrupted.flag:
                save()
                status = "nonfinite" if bad is not None else "interrupted"
                message = (f"{bad} became {m[bad]} at epoch {epoch}" if bad is not None else
                           f"interrupted after epoch {epoch}") + f"; checkpoint saved in {ckpt_dir}"
                break
            out_of_time = max_minutes is not None and time.time() - started > 60 * max_minutes
            if epoch % t.checkpoint_every == 0 or epoch == epochs or out_of_time:
                save()
            if out_of_time:
                bar.write(f"max_minutes {max_minutes} reached after epoch {epoch}")
                break
    bar.close()
    writer.close()
    wall["train_s"] = round(time.time() - started, 1)  # every epoch of this process, compile included
    result = TrainResult(status, epoch, int(carry.train.env_steps), message=message)
    if status != "done" or not main:
        return result
    t_eval = time.time()
    params = jax.device_get(carry.train.actor_params)  # off the mesh: evaluation runs on one device
    if grow_fn is not None:  # evaluated and exported with the experience it gathered
        bank = train_bank
    if t.eval_episodes:
        results = final_evaluation(config, spec, bank, params, t.eval_episodes, t.seed)
    else:
        results = dict(skipped="eval_episodes 0")
    wall.update(eval_s=round(time.time() - t_eval, 1))
    export_bank = learners.of(config).export_bank
    if export_bank is not None:  # GC-TTT: the replay D its test-time training reads
        t_replay = time.time()
        bank = export_bank(config, spec, bank, params)
        wall["replay_s"] = round(time.time() - t_replay, 1)
    wall["total_s"] = round(time.time() - t_start, 1)
    results.update(suite=spec.name, env_steps=result.env_steps, bank_dir=bank_dir, command=command,
                   device=_run_device(num_devices), wall=wall)
    with open(os.path.join(run_dir, "eval.json"), "w") as f:
        json.dump(results, f, indent=1)
    result.eval, result.policy_dir = results, os.path.join(run_dir, "policy")
    checkpoint.export_policy(result.policy_dir, params, config, bank, overwrite=True)
    return result


def _run_device(num_devices: int) -> str:
    count = f" x {num_devices}" if num_devices > 1 else ""
    procs = f" over {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return device_name() + count + procs


def _write_run_config(config: EFNConfig, spec: EnvSpec, run_dir: str, resume: bool, command: str,
                      num_devices: int, main: bool) -> None:
    path = os.path.join(run_dir, "config.json")
    if resume:
        if not os.path.exists(path):
            raise UsageError(f"resume: no config.json in {run_dir!r} (nothing to resume)")
        _check_resumable(read_run_config(run_dir), config, spec, run_dir)
    if main:
        with open(path, "w") as f:
            json.dump(dict(spec.identity, config=config_lib.to_dict(config), command=command,
                           device=_run_device(num_devices)), f, indent=1)
