"""Train EFN with vectorized residual SAC on the MJX suites.

    python train.py --num_envs 256                       # default suite and preset
    python train.py --preset smoke --suite long          # tiny CPU run
    python train.py --preset fast --num_envs 1024 --max_minutes 4.6 --suite long   # the GPU learning check
    python train.py --resume --run_dir runs/<name>       # continue exactly where a run stopped
    python train.py --num_envs 8192                      # data-parallel over all local GPUs (--devices auto)
    python train.py --distributed ...                    # several hosts (README.md, "Scaling out")

Writes under the run directory: config.json, metrics.jsonl, tb/ (TensorBoard), checkpoints/ (orbax, full
training state for exact resume), eval.json (EFN vs the frozen base policy) and policy/ (the exported policy
that eval.py loads).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time

LOSS_METRICS = ("critic_loss", "actor_loss", "alpha_loss", "mean_q", "entropy", "reward_train")


class UsageError(Exception):
    """A problem with the user's input, reported as one line without a traceback."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--num_envs", type=int, default=None, help="parallel envs (default: the preset's)")
    p.add_argument("--suite", default="spatial", help="spatial | object | goal | long | all (every task of every suite)")
    p.add_argument("--tasks", default=None, help="train on one task of the suite (default: all its tasks)")
    p.add_argument("--preset", default="default", help="smoke | default | fast | paper (paper has the paper's shapes, "
                   "for the networks and act latency; the shipped MJX suites need those of the others)")
    p.add_argument("--total_steps", type=int, default=None, help="env decision steps over all envs")
    p.add_argument("--steps_per_epoch", type=int, default=None, help="actor steps per jitted epoch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--physics", choices=("jax", "warp"), default="jax",
                   help="MJX backend of the env's physics step (warp needs warp-lang: pip install -e '.[warp]')")
    p.add_argument("--run_dir", default=None, help="default: runs/<suite>-<preset>-s<seed>")
    p.add_argument("--bank_dir", default=None, help="offline bank directory (built if missing, reused if it matches)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --run_dir")
    p.add_argument("--log_every", type=int, default=None, help="epochs between log lines")
    p.add_argument("--checkpoint_every", type=int, default=None, help="epochs between checkpoints")
    p.add_argument("--eval_episodes", type=int, default=None,
                   help="final evaluation episodes (EFN and base); 0 skips it (eval.py evaluates the export)")
    p.add_argument("--max_minutes", type=float, default=None,
                   help="stop training after this wall time (then checkpoint, evaluate and export as usual)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. --set sac.batch_size=128 (repeatable)")
    s = p.add_argument_group("scaling out (README.md, 'Scaling out')")
    s.add_argument("--devices", default="auto", help="devices to train on: auto = all (every process's under "
                   "--distributed), or a count (the first N local devices)")
    s.add_argument("--groups", type=int, default=None, help="data-parallel groups G (default: the number of devices;"
                   " a multiple of it). G groups train alike (to float rounding) on any number of devices")
    s.add_argument("--bank_placement", choices=("auto", "replicated", "sharded"), default=None,
                   help="experience bank on every device, or split by rows (auto: by its size)")
    s.add_argument("--distributed", action="store_true", help="multi-host: jax.distributed.initialize first")
    s.add_argument("--coordinator_address", default=os.environ.get("JAX_COORDINATOR_ADDRESS"),
                   help="host:port of process 0 (env JAX_COORDINATOR_ADDRESS; auto-detected on SLURM etc.)")
    s.add_argument("--num_processes", type=int, default=_env_int("JAX_NUM_PROCESSES"),
                   help="number of processes (env JAX_NUM_PROCESSES)")
    s.add_argument("--process_id", type=int, default=_env_int("JAX_PROCESS_ID"),
                   help="this process's index (env JAX_PROCESS_ID)")
    g = p.add_argument_group("ablations and baselines")
    g.add_argument("--no_retrieval", action="store_true", help="ResAct-style residual: no retrieval")
    g.add_argument("--reward", choices=("dense", "env"), default=None, help="env = sparse success (w/o dense)")
    g.add_argument("--no_instruction_filter", action="store_true")
    g.add_argument("--no_efficiency_prior", action="store_true")
    g.add_argument("--no_anti_idle", action="store_true", help="w_lazy = w_mot = 0")
    g.add_argument("--direct_action", action="store_true", help="no base action: the actor outputs the action")
    g.add_argument("--no_sac", action="store_true", help="deterministic actor without entropy (w/o SAC)")
    g.add_argument("--admission", choices=("success", "success_near", "all"), default=None,
                   help="which base rollouts the offline bank keeps")
    args = p.parse_args(argv)
    for name in ("num_envs", "total_steps", "steps_per_epoch", "log_every", "checkpoint_every", "groups"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            p.error(f"--{name} must be positive, got {value}")
    if args.eval_episodes is not None and args.eval_episodes < 0:
        p.error(f"--eval_episodes must be >= 0 (0 skips the final evaluation), got {args.eval_episodes}")
    if args.devices != "auto" and not (args.devices.isdigit() and int(args.devices) > 0):
        p.error(f"--devices must be auto or a positive count, got {args.devices!r}")
    return args


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    return int(value) if value not in (None, "") else None


def build_config(args):
    from efn_jax import config as config_lib

    try:
        cfg = config_lib.get_preset(args.preset)
    except ValueError as e:
        raise UsageError(str(e)) from None
    train = {k: getattr(args, k) for k in ("num_envs", "total_steps", "steps_per_epoch", "log_every",
                                           "checkpoint_every", "eval_episodes") if getattr(args, k) is not None}
    train["seed"] = args.seed
    if getattr(args, "groups", None) is not None:
        train["groups"] = args.groups
    if getattr(args, "bank_placement", None) is not None:
        train["bank_placement"] = args.bank_placement
    sac = {}
    if args.no_retrieval:
        sac.update(use_retrieval=False, reward_source="env")
    if args.reward:
        sac["reward_source"] = args.reward
    if args.direct_action:
        sac["direct_action"] = True
    if args.no_sac:
        sac["deterministic"] = True
    retrieval = {}
    if args.no_instruction_filter:
        retrieval["use_instruction_filter"] = False
    if args.no_efficiency_prior:
        retrieval["use_efficiency_prior"] = False
    reward = dict(w_lazy=0.0, w_mot=0.0) if args.no_anti_idle else {}
    bank = {"admission": args.admission} if args.admission else {}
    try:
        cfg = cfg.replace(train=train, sac=sac, retrieval=retrieval, reward=reward, bank=bank)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        return config_lib.override(cfg, args.set)
    except ValueError as e:
        raise UsageError(f"--set: {e}") from None


def check_writable(path: str) -> None:
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, ".write-test")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"run directory {path!r} is not writable: {e.strerror}") from None


# ----------------------------------------------------------------------------- envs + efn_jax glue
def make_env(suite: str, tasks: str | None, num_envs: int, physics: str = "jax"):
    """(batched auto-resetting env, its frozen base policy, number of task ids, longest horizon). ``physics``: the
    MJX backend ("jax" or "warp")."""
    import envs

    name = suite if not tasks else f"{suite}/{tasks}"
    try:
        env = envs.make_batched(name, num_envs, impl=physics)
    except (ValueError, ImportError) as e:
        raise UsageError(str(e)) from None
    names = envs.list_tasks(suite) if not tasks else [name]
    horizon = max(t.horizon for t in envs.tasks.TASKS if envs.tasks.full_name(t) in names)
    return env, env.base_policy, len(envs.tasks.TASKS), horizon


def check_shapes(config, policy, what: str) -> None:
    """The config's token, action and instruction shapes must be the ones the env's base policy produces."""
    s, p = config.shapes, policy.shapes
    got = (tuple(s.token_shape), tuple(s.action_shape), s.instruction_dim)
    want = (tuple(p.token_shape), tuple(p.action_shape), p.instruction_dim)
    if got != want:
        raise UsageError(f"{what} was built for tokens {got[0]}, actions {got[1]}, instructions {got[2]}; the MJX "
                         f"suite's base policy gives {want[0]}, {want[1]}, {want[2]}")


def bank_fingerprint(cfg, suite: str, tasks: str | None, physics: str = "jax") -> str:
    import hashlib

    import envs

    fields = dict(env_version=envs.ENV_VERSION, suite=suite, tasks=tasks, shapes=dataclasses.asdict(cfg.shapes),
                  rollouts=cfg.bank.rollouts_per_task, admission=cfg.bank.admission, seed=cfg.train.seed)
    if physics != "jax":  # the JAX backend's banks keep the names they had before the choice existed
        fields["physics"] = physics
    key = json.dumps(fields, sort_keys=True)
    return hashlib.sha1(key.encode()).hexdigest()[:10]


def offline_bank(cfg, suite: str, tasks: str | None, bank_dir: str | None, write: bool = True, physics: str = "jax"):
    """The offline bank of base-policy rollouts (App. C.1): loaded from ``bank_dir`` when it matches the config,
    else built once by rolling out the frozen base policy on every task of the suite (MJX backend ``physics``) and
    saved there (unless ``write`` is False: the processes other than 0 of a multi-host run build the same bank and
    do not save it)."""
    import jax
    import jax.numpy as jnp

    from efn_jax import bank as bank_lib
    from efn_jax.collect import append_episodes, base_controller, run_episodes

    explicit = bank_dir is not None
    bank_dir = bank_dir or os.path.join("runs", "banks", f"{suite}-{bank_fingerprint(cfg, suite, tasks, physics)}")
    s = cfg.shapes
    if os.path.exists(os.path.join(bank_dir, "meta.json")):
        try:
            bank = bank_lib.load(bank_dir)
        except bank_lib.BankFormatError as e:
            raise UsageError(f"bank at {bank_dir!r} cannot be used: {e}") from None
        if (bank.token_shape, bank.action_shape, bank.instruction_dim) != (s.token_shape, s.action_shape,
                                                                             s.instruction_dim):
            raise UsageError(f"bank at {bank_dir!r} was built for tokens {bank.token_shape}, actions "
                             f"{bank.action_shape}, instructions {bank.instruction_dim}; this config needs "
                             f"{s.token_shape}, {s.action_shape}, {s.instruction_dim}")
        print(f"bank: reusing {bank_dir} ({int(bank_lib.num_rollouts(bank))} rollouts, "
              f"{int(bank_lib.num_rows(bank))} steps)")
        require_candidates(cfg, bank, bank_dir)
        return bank, bank_dir
    if explicit and os.path.exists(bank_dir) and os.listdir(bank_dir):
        raise UsageError(f"--bank_dir {bank_dir!r} exists but holds no bank (no meta.json)")
    import envs

    num_tasks = len(envs.list_tasks(suite)) if not tasks else 1
    episodes_n = cfg.bank.rollouts_per_task * num_tasks
    env, policy, num_task_ids, horizon = make_env(suite, tasks, episodes_n, physics)
    check_shapes(cfg, policy, f"config {cfg.name!r}")
    t0 = time.time()
    episodes = jax.jit(lambda rng: run_episodes(env, policy, base_controller, (), episodes_n, horizon, rng))(
        jax.random.key(cfg.train.seed + 10_000))
    admit = episodes.finished
    if cfg.bank.admission == "success":
        admit = admit & episodes.success
    elif cfg.bank.admission == "success_near":
        admit = admit & (episodes.success | episodes.near_success())
    max_rollouts = max(cfg.bank.max_rollouts, episodes_n)
    bank = bank_lib.create(max_rollouts * horizon, s.token_shape, s.action_shape, s.instruction_dim, max_rollouts,
                           num_tasks=num_task_ids, retention=cfg.bank.retention, seed=cfg.train.seed)
    bank = jax.jit(append_episodes, static_argnums=2)(bank, episodes, policy, admit)
    if write:
        bank_lib.save(bank, bank_dir)
    rate = float(jnp.mean(episodes.success))
    print(f"bank: built {bank_dir} from {episodes_n} base rollouts (base success {100 * rate:.1f}%, "
          f"{int(bank_lib.num_rows(bank))} steps) in {time.time() - t0:.0f}s")
    require_candidates(cfg, bank, bank_dir)
    return bank, bank_dir


def require_candidates(cfg, bank, bank_dir: str) -> None:
    """EFN learns only from steps that retrieved a bank row with a successor; a bank without one would train on
    fully masked batches and finish having learned nothing."""
    from efn_jax.retrieval import retrievable_rows

    if cfg.sac.use_retrieval and not bool(retrievable_rows(bank).any()):
        raise UsageError(f"the offline bank {bank_dir!r} holds no step with a successor (admission "
                         f"{cfg.bank.admission!r}, {cfg.bank.rollouts_per_task} rollouts per task): retrieval would "
                         "never find a candidate; use --admission all or more rollouts per task")


class Interrupted:
    """Ctrl-C sets a flag; the run saves a checkpoint at the end of the current epoch and exits cleanly."""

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


class NullWriter:
    """Stands in for the TensorBoard writer on the processes other than 0 of a multi-host run."""

    def add_scalar(self, *args, **kwargs):
        pass

    def close(self):
        pass


def command_line(script: str, argv) -> str:
    """The command that ran ``script`` (train.py, eval.py) with ``argv``, quoted for a shell."""
    import shlex

    return f"python {script} " + " ".join(shlex.quote(a) for a in argv)


def device_name(device) -> str:
    """'gpu NVIDIA H100 80GB HBM3', or just 'cpu' where the kind repeats the platform."""
    kind = getattr(device, "device_kind", "")
    return device.platform if kind in ("", device.platform) else f"{device.platform} {kind}"


def host_metrics(metrics) -> dict:
    return {k: float(v) for k, v in metrics.items()}


def first_nonfinite(metrics: dict) -> str | None:
    for name in LOSS_METRICS:
        if name in metrics and not math.isfinite(metrics[name]):
            return name
    return None


def evaluate(cfg, suite: str, tasks: str | None, bank, params, episodes: int, seed: int, physics: str = "jax") -> dict:
    """EFN (frozen, deterministic) and the frozen base policy on the same reset keys, one episode per env."""
    import jax
    import jax.numpy as jnp

    from efn_jax.metrics import gap_outside_intervals, summarize
    from efn_jax.training import Trainer

    env, policy, _, horizon = make_env(suite, tasks, episodes, physics)
    trainer = Trainer(cfg, env, policy, episodes)
    rng = jax.random.key(seed + 20_000)
    run = jax.jit(lambda p, b, r, u: trainer.evaluate(p, b, r, horizon, use_residual=u))  # one compile for both
    results = {}
    for name, use_residual in (("efn", True), ("base", False)):
        eps = run(params, bank, rng, jnp.asarray(use_residual))
        results[name] = summarize(eps.success, eps.steps, eps.finished)
    results["efn_beats_base"] = gap_outside_intervals(results["efn"], results["base"])
    return results


def parallel_trainer(cfg, args, bank):
    """The trainer over ``args.num_devices`` devices with ``cfg.train.groups`` groups (plain with one group), and
    the bank placed for it."""
    from efn_jax.parallel import ParallelTrainer
    from efn_jax.sharding import choose_bank_placement, make_mesh, tree_nbytes

    t = cfg.train
    if args.physics == "warp" and t.groups > 1:  # Warp's shared contact arrays cannot be split into groups
        raise UsageError(f"--physics warp trains one group on one device; got {t.groups} groups (pass --devices 1)")
    mesh = make_mesh(args.num_devices)
    env, policy, _, _ = make_env(args.suite, args.tasks, t.num_envs // t.groups, args.physics)
    check_shapes(cfg, policy, f"config {cfg.name!r}")
    try:
        placement = choose_bank_placement(bank, mesh, t.bank_placement, t.bank_replicate_fraction)
        trainer = ParallelTrainer(cfg, env, policy, mesh, bank_sharded=placement == "sharded")
    except ValueError as e:
        raise UsageError(str(e)) from None
    if t.groups > 1:
        print(f"data parallel: {t.groups} groups of {t.num_envs // t.groups} envs (batch "
              f"{cfg.sac.batch_size // t.groups} each) on {mesh.devices.size} device(s); bank "
              f"{tree_nbytes(bank) / 2**20:.0f} MiB {placement}")
    return trainer, trainer.place_bank(bank)


def jit_epoch(trainer):
    """The compiled training epoch: ``epoch_fn(carry, bank, steps_per_epoch)``. The carry is donated, so its
    replay buffer is updated in place. Tests compile the same program (and so share the persistent cache)."""
    import jax

    return jax.jit(trainer.epoch, static_argnums=2, donate_argnums=0)


def train_run(cfg, args, run_dir: str) -> int:
    import jax
    import numpy as np
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    from efn_jax import checkpoint

    main = jax.process_index() == 0  # multi-host: process 0 writes logs, evaluates and exports
    t_start = time.time()
    bank, bank_dir = offline_bank(cfg, args.suite, args.tasks, args.bank_dir, write=main, physics=args.physics)
    wall = dict(bank_s=round(time.time() - t_start, 1))
    trainer, train_bank = parallel_trainer(cfg, args, bank)
    t = cfg.train
    steps_per_epoch = t.steps_per_epoch
    epochs = max(1, math.ceil(t.total_steps / (t.num_envs * steps_per_epoch)))
    ckpt_dir = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    carry = jax.jit(trainer.init)(trainer.replicate(jax.random.key(t.seed)), train_bank)
    start_epoch = 0
    if args.resume:
        step = checkpoint.latest_step(ckpt_dir)
        if step is None:
            raise UsageError(f"--resume: no checkpoint under {ckpt_dir!r}")
        carry = checkpoint.restore_checkpoint(ckpt_dir, carry, step)
        start_epoch = step
        print(f"resumed from epoch {step} ({int(carry.train.env_steps)} env steps)")
    epoch_fn = jit_epoch(trainer)
    save = lambda epoch, c: checkpoint.save_checkpoint(ckpt_dir, epoch, c)
    log_path = os.path.join(run_dir, "metrics.jsonl") if main else os.devnull
    writer = SummaryWriter(os.path.join(run_dir, "tb")) if main else NullWriter()
    status = 0
    bar = tqdm(total=epochs * t.num_envs * steps_per_epoch, initial=start_epoch * t.num_envs * steps_per_epoch,
               unit="step", unit_scale=True, dynamic_ncols=True, desc="train", disable=not main)
    started = time.time()
    with Interrupted() as interrupted, open(log_path, "a") as log:
        epoch = start_epoch
        while epoch < epochs:
            t0 = time.time()
            carry, metrics = epoch_fn(carry, train_bank, steps_per_epoch)
            m = host_metrics(metrics)
            epoch += 1
            m.update(epoch=epoch, sps=t.num_envs * steps_per_epoch / (time.time() - t0), wall=time.time())
            log.write(json.dumps(m) + "\n")
            log.flush()
            for k, v in m.items():
                writer.add_scalar(k, v, int(m["env_steps"]))
            bar.update(t.num_envs * steps_per_epoch)
            bar.set_postfix(sps=f"{m['sps']:.0f}", success=f"{m['success_rate']:.2f}", r=f"{m['reward_raw']:.3f}",
                            q=f"{m['mean_q']:.2f}")
            if main and epoch % t.log_every == 0:
                bar.write(f"epoch {epoch}/{epochs} steps {int(m['env_steps'])} sps {m['sps']:.0f} "
                          f"success {m['success_rate']:.3f} reward {m['reward_raw']:.4f} alpha {m['alpha']:.3g} "
                          f"critic {m['critic_loss']:.3g} residual {m['residual_norm']:.3f}")
            bad = first_nonfinite(m)
            if bad is not None:
                save(epoch, carry)
                print(f"\ntrain.py: stopping: {bad} became {m[bad]} at epoch {epoch}; checkpoint saved in "
                      f"{ckpt_dir}", file=sys.stderr)
                status = 3
                break
            if interrupted.flag:
                save(epoch, carry)
                print(f"\ninterrupted: checkpoint of epoch {epoch} saved in {ckpt_dir}", file=sys.stderr)
                status = 130
                break
            out_of_time = args.max_minutes is not None and time.time() - started > 60 * args.max_minutes
            if epoch % t.checkpoint_every == 0 or epoch == epochs or out_of_time:
                save(epoch, carry)
            if out_of_time:
                bar.write(f"--max_minutes {args.max_minutes} reached after epoch {epoch}")
                break
    bar.close()
    writer.close()
    wall["train_s"] = round(time.time() - started, 1)  # every epoch of this process, compile included
    if status or not main:
        return status
    t_eval = time.time()
    params = jax.device_get(carry.train.actor_params)  # off the mesh: evaluation runs on one device
    if t.eval_episodes:
        results = evaluate(cfg, args.suite, args.tasks, bank, params, t.eval_episodes, t.seed, args.physics)
    else:
        results = dict(skipped="--eval_episodes 0")
    wall.update(eval_s=round(time.time() - t_eval, 1), total_s=round(time.time() - t_start, 1))
    results.update(suite=args.suite, env_steps=int(carry.train.env_steps), bank_dir=bank_dir,
                   command=args.command, device=args.device_name, wall=wall)
    with open(os.path.join(run_dir, "eval.json"), "w") as f:
        json.dump(results, f, indent=1)
    labels = dict(base="base", efn="efn" if cfg.sac.use_retrieval else "resact")  # the JSON key stays "efn"
    for name, label in labels.items():
        if name in results:
            r = results[name]
            print(f"eval {label:>6}: success {r['success']:.1f}% [{r['ci_low']:.1f}, {r['ci_high']:.1f}] over "
                  f"{r['episodes']} episodes, {r['steps']:.1f} steps when successful")
    checkpoint.export_policy(os.path.join(run_dir, "policy"), params, cfg, bank, overwrite=True)
    print(f"exported policy to {os.path.join(run_dir, 'policy')}")
    return 0


RESUME_MAY_CHANGE = ("total_steps", "bank_placement", "bank_replicate_fraction")  # length and bank placement


def same_run(saved: dict, current: dict, args) -> bool:
    """A resumed run must match the saved one in everything but its length (``--total_steps``) and where its bank
    lives (fields added since the run was saved take their defaults)."""
    from efn_jax import config as config_lib

    strip = lambda c: {**c, "train": {k: v for k, v in c["train"].items() if k not in RESUME_MAY_CHANGE}}
    try:
        saved_config = config_lib.to_dict(config_lib.from_dict(saved["config"]))
    except (TypeError, ValueError) as e:
        raise UsageError(f"--resume: the saved config.json cannot be read ({e})") from None
    return (strip(saved_config) == strip(current) and saved["suite"] == args.suite
            and saved.get("tasks") == args.tasks and saved.get("physics", "jax") == args.physics)


def main(argv=None) -> int:
    args = parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return run(args)
    except UsageError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2


def init_distributed(args) -> None:
    """``jax.distributed.initialize`` from the flags (None where not given: JAX's cluster auto-detection)."""
    import jax

    try:
        jax.distributed.initialize(coordinator_address=args.coordinator_address, num_processes=args.num_processes,
                                   process_id=args.process_id)
    except (RuntimeError, ValueError) as e:
        raise UsageError(f"--distributed: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def resolve_devices(args) -> None:
    """``args.num_devices`` (the mesh size) from ``--devices`` and ``args.groups`` (default: one per device)."""
    import jax

    available = jax.device_count()  # every process's devices under --distributed
    n = available if args.devices == "auto" else int(args.devices)
    if n > available:
        raise UsageError(f"--devices {n}: only {available} device(s) available")
    if args.distributed and n != available:
        raise UsageError(f"--distributed trains on all {available} devices of all processes; use --devices auto")
    groups = args.groups or n
    if groups % n:
        raise UsageError(f"--groups {groups} must be a multiple of the number of devices ({n})")
    args.num_devices, args.groups = n, groups


def run(args) -> int:
    # compiled programs are cached across runs (a second run of the same config skips most compilation)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/efn-jax/xla"))
    import jax

    if args.distributed:
        init_distributed(args)
    resolve_devices(args)
    cfg = build_config(args)

    from efn_jax import config as config_lib

    import envs

    try:
        task_names = envs.list_tasks(args.suite)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.tasks and f"{args.suite}/{args.tasks}" not in task_names:
        raise UsageError(f"unknown task {args.tasks!r} in suite {args.suite!r}; valid: "
                         + ", ".join(t.split("/", 1)[1] for t in task_names))
    run_dir = args.run_dir or os.path.join("runs", f"{args.suite}-{cfg.name}-s{args.seed}")
    check_writable(run_dir)
    device = jax.devices()[0]
    count = f" x {args.num_devices}" if args.num_devices > 1 else ""
    procs = f" over {jax.process_count()} processes" if jax.process_count() > 1 else ""
    args.device_name = device_name(device) + count + procs
    args.command = command_line("train.py", getattr(args, "argv", []))
    print(f"device: {args.device_name}")
    if device.platform == "cpu" and cfg.name != "smoke":
        print("note: running on CPU; the default budget expects a GPU (use --preset smoke for a quick CPU run)")
    saved_cfg_path = os.path.join(run_dir, "config.json")
    if args.resume:
        if not os.path.exists(saved_cfg_path):
            raise UsageError(f"--resume: no config.json in {run_dir!r} (nothing to resume)")
        with open(saved_cfg_path) as f:
            saved = json.load(f)
        why = envs.version_mismatch(saved.get("env_version"))
        if why:
            raise UsageError(f"--resume: the run in {run_dir!r} {why}")
        saved_groups = saved["config"].get("train", {}).get("groups", 1)
        if saved_groups != cfg.train.groups:
            raise UsageError(f"--resume: the run in {run_dir!r} trained {saved_groups} data-parallel group(s); pass "
                             f"--groups {saved_groups} (on any number of devices that divides it)")
        if not same_run(saved, config_lib.to_dict(cfg), args):
            raise UsageError(f"--resume: the flags differ from the run saved in {run_dir!r}; pass the same flags "
                             "(only --total_steps may grow)")
    if jax.process_index() == 0:
        with open(saved_cfg_path, "w") as f:
            json.dump(dict(suite=args.suite, tasks=args.tasks, env_version=envs.ENV_VERSION, physics=args.physics,
                           config=config_lib.to_dict(cfg), command=args.command, device=args.device_name),
                      f, indent=1)
    return train_run(cfg, args, run_dir)


if __name__ == "__main__":
    sys.exit(main())
