"""What a run will hold in memory, by arithmetic and shape inference before anything is allocated, and the one-line
refusals of what cannot fit: the offline bank while it is collected, the training state (the replay buffer, the
envs, the bank), and an evaluation's bank and recorded waves.

    footprint.check_bank_fits(config, spec)            # raises UsageError naming the size and how to shrink it
    footprint.check_training_fits(config, spec, num_devices=1)    # both: plan= the bank's plan, where it is known
    footprint.check_eval_fits(config, spec, wave_envs=512, max_vol=1000, offline_rollouts=640)

Every check compares with ``available_memory()`` (a device's free memory, or the host's on the CPU) unless given
``available``, and passes where that is unknown. The figures are lower bounds of what the run needs (compiled
programs hold temporaries on top), so a refusal is certain and a pass is not a promise.
"""
from __future__ import annotations

import os

import jax

from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.learning.sharding import tree_nbytes
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.plan import BankPlan, plan_bank

FIT_FRACTION = 0.8  # the share of the available memory a suggested smaller size may take


def size(x: int) -> str:
    """Bytes as GB or MB, one decimal."""
    return f"{x / 1e9:.1f} GB" if x >= 1e8 else f"{x / 1e6:.1f} MB"


def available_memory(device=None) -> tuple[int | None, str]:
    """(bytes free for new arrays on ``device`` (default: the first local device, where the offline bank is
    built), what they are): the allocator's limit less what is in use on a GPU or TPU, the host's available
    memory (MemAvailable) on the CPU; None where neither is known."""
    device = device or jax.local_devices()[0]
    try:
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory statistics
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


def _available(available: int | None) -> tuple[int | None, str]:
    return available_memory() if available is None else (available, "memory")


def _largest_fitting(current: int, need_of, available: int) -> int:
    """The largest count below ``current`` whose ``need_of(count)`` takes at most ``FIT_FRACTION`` of
    ``available`` (0 where none does); ``need_of`` grows about linearly with the count."""
    fits = min(current - 1, int(current * FIT_FRACTION * available // max(need_of(current), 1)))
    while fits >= 1 and need_of(fits) > FIT_FRACTION * available:
        fits -= 1
    return max(fits, 0)


# ----------------------------------------------------------------------------------------------- offline bank
def offline_bank_bytes(config: EFNConfig, spec, plan: BankPlan | None = None) -> dict:
    """The device memory ``offline.collect`` needs for ``plan`` (default: ``plan_bank``), by arithmetic (nothing is
    built): ``bank``, the bytes of the bank it creates (``bank.estimate_bytes``); ``recorded``, the bytes of the
    rollouts it records at once ([n, horizon, L, C] float32 tokens and two [n, horizon, T_a, D_a] latent actions:
    the base policy's ``n`` rollouts, or one wave of demonstrations); ``peak``, what is held at once: for base
    rollouts the recorded rollouts and the bank twice (``append_episodes`` fills a copy of the empty bank), at least
    the recorded frames twice while they are collected (stacked by the scan, then transposed); for demonstrations
    the bank (filled in place) and three waves (the last one's, and the next one's stacked and transposed). The
    envs' own state comes on top."""
    plan, s, horizon = plan_bank(config, spec) if plan is None else plan, config.shapes, spec.horizon
    bank = bank_lib.estimate_bytes(plan.slots * horizon, s.token_shape, s.action_shape, s.instruction_dim,
                                   plan.slots, num_tasks=spec.num_task_ids)
    recorded = plan.envs_at_once * horizon * step_bytes(config)
    peak = bank + 3 * recorded if plan.demos is not None else max(recorded + 2 * bank, 2 * recorded)
    return dict(bank=bank, recorded=recorded, peak=peak, rollouts=plan.rollouts, slots=plan.slots,
                rows=plan.slots * horizon)


def step_bytes(config: EFNConfig) -> int:
    """The bytes one recorded decision step holds: its float32 frame, base and executed latent actions."""
    s = config.shapes
    return 4 * (s.num_tokens * s.token_dim + 2 * s.action_tokens * s.action_dim)


def check_bank_fits(config: EFNConfig, spec, available: int | None = None, plan: BankPlan | None = None) -> None:
    """Refuses, in one line and before anything is built, an offline bank (``plan``, default ``plan_bank``) whose
    collection needs more memory than ``available`` bytes (default: ``available_memory()``; not checked where
    unknown): its size, the memory there is, and how to shrink it."""
    available, where = _available(available)
    need = offline_bank_bytes(config, spec, plan)
    if available is None or need["peak"] <= available:
        return
    b = config.bank
    if b.source == "demos":
        what = f"{need['rollouts']:,} site demonstrations"
        shrink = ("smaller demonstration counts (--site_demos N, --set bank.demo_levels=...), a smaller "
                  "bank.grow_cap, fewer tasks or sites (--tasks, --sites)")
    else:
        what = (f"{need['rollouts']:,} base rollouts ({b.rollouts_per_task} per task x {len(spec.task_ids)} tasks"
                + (f" x {spec.num_sites} sites)" if spec.num_sites > 1 else ")"))
        peak = lambda r: offline_bank_bytes(config.replace(bank=dict(rollouts_per_task=r)), spec)["peak"]
        fits = _largest_fitting(b.rollouts_per_task, peak, available)
        shrink = (f"--set bank.rollouts_per_task={fits} (now {b.rollouts_per_task})" if fits >= 1 else
                  "fewer than 1 rollout per task (none fits)") + ", fewer tasks or sites (--tasks, --sites)"
    raise UsageError(f"the offline bank does not fit: {what} of {spec.horizon} steps make a {size(need['bank'])} "
                     f"bank ({need['rows']:,} rows) and need {size(need['peak'])} at once while collected, but "
                     f"{size(available)} of {where} is available; shrink it with {shrink}, or a shorter horizon")


# ----------------------------------------------------------------------------------------------- training
def training_bytes(config: EFNConfig, spec, num_devices: int = 1, plan: BankPlan | None = None) -> dict:
    """The training state one device holds, by shape inference (``jax.eval_shape`` of ``Trainer.init`` on an
    abstract bank: nothing is allocated): ``replay``, its replay buffers; ``envs``, the rest of its groups'
    carries (the envs' state, their observations and retrieval, the growth record, the networks and optimizer
    states); ``bank``, the offline bank (``plan``, default ``plan_bank``); ``total``. Also ``per_transition``, the
    bytes of one replay entry, and ``per_env``, the bytes ``envs`` takes per env."""
    from efn_jax.running.parallel import group_config
    from efn_jax.running.trainer import Trainer, teacher_for

    t = config.train
    try:
        one = group_config(config) if t.groups > 1 else config
        n = one.train.num_envs
        trainer = Trainer(one, spec.make_env(n), spec.policy, horizon=spec.horizon, teacher=teacher_for(one, spec))
    except ValueError as e:  # sizes that do not split, a teacher the spec lacks
        raise UsageError(str(e)) from None
    need, s = offline_bank_bytes(config, spec, plan), config.shapes
    bank = jax.eval_shape(lambda: bank_lib.create(need["rows"], s.token_shape, s.action_shape, s.instruction_dim,
                                                  need["slots"], num_tasks=spec.num_task_ids))
    carry = jax.eval_shape(trainer.init, jax.random.key(0), bank)
    groups = need_groups(config, num_devices)
    replay = groups * tree_nbytes(carry.replay)
    envs = groups * (tree_nbytes(carry) - tree_nbytes(carry.replay))
    return dict(replay=replay, envs=envs, bank=need["bank"], total=replay + envs + need["bank"],
                per_transition=tree_nbytes(carry.replay.data) // max(1, one.sac.replay_capacity),
                per_env=envs // max(1, groups * n))


def check_training_fits(config: EFNConfig, spec, num_devices: int = 1, available: int | None = None,
                        plan: BankPlan | None = None) -> None:
    """Refuses, in one line and before anything is allocated, a training state (``training_bytes``) that takes more
    than the memory available on one device, naming its parts and how to shrink them to ``FIT_FRACTION`` of that
    memory (``_training_shrink``)."""
    available, where = _available(available)
    if available is None:
        return
    need = training_bytes(config, spec, num_devices, plan)
    if need["total"] <= available:
        return
    s, t = config.sac, config.train
    shrink = _training_shrink(config, need, FIT_FRACTION * available - need["bank"], num_devices)
    raise UsageError(f"training does not fit: its replay buffer ({s.replay_capacity:,} transitions x "
                     f"{need['per_transition']:,} bytes = {size(need['replay'])}), {t.num_envs:,} envs' state "
                     f"({size(need['envs'])}) and the offline bank ({size(need['bank'])}) need "
                     f"{size(need['total'])}, but {size(available)} of {where} is available; shrink it with "
                     f"{shrink}")


def _training_shrink(config: EFNConfig, need: dict, room: float, num_devices: int) -> str:
    """How to shrink a training state to ``room`` bytes: the replay capacity where the envs take at most half of it,
    the envs where the replay does, else both to half each. ``per_env`` counts the networks too, so the envs
    suggested fit with room to spare."""
    t, groups = config.train, need_groups(config, num_devices)
    devices = max(1, t.groups // groups)  # one device holds 1 / devices of the replay and of the envs
    if room <= 0:
        return "a smaller offline bank (--set bank.rollouts_per_task=N)"
    replay_room, envs_room = ((room - need["envs"], None) if need["envs"] <= room / 2 else
                              (None, room - need["replay"]) if need["replay"] <= room / 2 else (room / 2, room / 2))
    fixes = []
    num_envs = t.num_envs
    if envs_room is not None:
        num_envs = int(envs_room * devices // max(1, need["per_env"])) // t.groups * t.groups
        fixes.append(f"--num_envs {num_envs}" if num_envs >= t.groups else "fewer envs")
    if replay_room is not None:
        capacity = int(replay_room * devices // max(1, need["per_transition"]))
        fixes.append(f"--set sac.replay_capacity={capacity}" if capacity >= max(num_envs, 1) else
                     "a smaller sac.replay_capacity")
    return " and ".join(fixes)


def need_groups(config: EFNConfig, num_devices: int) -> int:
    """The data-parallel groups one device holds."""
    return max(1, config.train.groups // max(1, num_devices))


# ----------------------------------------------------------------------------------------------- evaluation
def eval_bytes(config: EFNConfig, spec, *, wave_envs: int, max_vol: int, offline_rollouts: int) -> dict:
    """An evaluation's largest arrays, by arithmetic: ``bank``, the bank every growth method starts from
    (``growth.starting_bank``: room for the offline rollouts and ``max_vol`` more per task and site, in slots of the
    horizon); ``waves``, one wave's recorded frames and actions (``wave_envs`` x horizon steps), twice (stacked by
    the scan, then transposed); ``total``."""
    s, h = config.shapes, spec.horizon
    rollouts = int(offline_rollouts) + int(max_vol) * len(spec.task_ids) * spec.num_sites
    bank = bank_lib.estimate_bytes(rollouts * h, s.token_shape, s.action_shape, s.instruction_dim, rollouts,
                                   num_tasks=spec.num_task_ids)
    waves = 2 * int(wave_envs) * h * step_bytes(config)
    return dict(bank=bank, waves=waves, total=bank + waves, rollouts=rollouts)


def check_eval_fits(config: EFNConfig, spec, *, wave_envs: int, max_vol: int, offline_rollouts: int,
                    available: int | None = None) -> None:
    """Refuses, in one line and before the evaluation starts, a bank and waves (``eval_bytes``) that take more
    than the memory available."""
    available, where = _available(available)
    need = eval_bytes(config, spec, wave_envs=wave_envs, max_vol=max_vol, offline_rollouts=offline_rollouts)
    if available is None or need["total"] <= available:
        return
    sites = f" x {spec.num_sites} sites" if spec.num_sites > 1 else ""
    raise UsageError(f"the evaluation of {spec.name!r} does not fit: its bank (room for Vol={max_vol} rollouts per "
                     f"task and site: {len(spec.task_ids)} tasks{sites}, {need['rollouts']:,} rollouts of "
                     f"{spec.horizon} steps) takes {size(need['bank'])} and its waves of {wave_envs} envs "
                     f"{size(need['waves'])}, {size(need['total'])} in all, but {size(available)} of {where} is "
                     "available; shrink it with a smaller --vol, fewer --wave_envs or fewer sites (--site_count)")
