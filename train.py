"""Train EFN with vectorized residual SAC on the MJX suites (a command line over ``efn_jax.running.experiment.train``).

    python train.py --num_envs 256                       # default suite and preset
    python train.py --preset smoke --suite long          # tiny CPU run
    python train.py --preset fast --num_envs 1024 --max_minutes 5 --suite long     # a short run on a GPU
    python train.py --resume --run_dir runs/<name>       # continue exactly where a run stopped
    python train.py --preset fast --method r2a           # a baseline of App. B.4: resact | r2a | gcttt
    python train.py --preset fast --ablation no_sac      # a row of the paper's ablation table
    python train.py --preset fast --base bc --suite goal # on the learned (behaviour-cloned) base policy
    python train.py --num_envs 8192                      # data-parallel over all local GPUs (--devices auto)
    python train.py --distributed ...                    # several hosts (README.md, "Scaling out")

Writes under the run directory: config.json, bank/ (the offline bank, unless --bank_dir), metrics.jsonl, tb/
(TensorBoard), checkpoints/ (orbax, full training state for exact resume), eval.json (EFN vs the frozen base
policy) and policy/ (the exported policy that eval.py loads). A directory that already holds a run is refused
unless --resume continues it. Ctrl-C stops at the next chunk boundary of the epoch (--chunk_steps), saves a
checkpoint and exits with status 130; a second Ctrl-C exits at once, keeping the last checkpoint.
"""
from __future__ import annotations

import math
import os
import shlex
import sys

EXIT = {"done": 0, "nonfinite": 3, "interrupted": 130}


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    return int(value) if value not in (None, "") else None


# The flags that set one config field, by group: (flag, section.field, what it is, what an unset flag leaves). Their
# type and choices are the config's; unset (None) they leave the field to the preset (or, for --groups, to the
# devices), except --seed, whose default is the config's (0)
PRESET = "the preset's"
CONFIG_FLAGS = {
    "main": (("num_envs", "train.num_envs", "parallel envs", PRESET),
             ("total_steps", "train.total_steps", "env decision steps over all envs", PRESET),
             ("steps_per_epoch", "train.steps_per_epoch", "actor steps per jitted epoch", PRESET),
             ("seed", "train.seed", "training seed (it names the default run directory too)", None),
             ("log_every", "train.log_every", "epochs between log lines", PRESET),
             ("checkpoint_every", "train.checkpoint_every", "epochs between checkpoints", PRESET),
             ("eval_episodes", "train.eval_episodes", "final evaluation episodes (EFN and base); 0 skips it (eval.py "
              "evaluates the export)", PRESET)),
    "scaling": (("groups", "train.groups", "data-parallel groups G: G groups train alike (to float rounding) on any "
                 "number of devices", "the number of devices; a multiple of it"),
                ("bank_placement", "train.bank_placement", "experience bank on every device, or split by rows "
                 "(auto: by its size)", PRESET)),
    "method": (("reward", "method.reward_source", "env = sparse success (w/o dense; no success bonus)",
                "the preset's and --method's"),
               ("admission", "bank.admission", "which base rollouts the offline bank keeps", PRESET)),
}


def config_flags(parser, group: str) -> None:
    """Adds the config flags of ``group`` (``CONFIG_FLAGS``) to ``parser``."""
    from efn_jax import config as config_lib
    from efn_jax.running import cli

    config = config_lib.EFNConfig()
    for flag, path, what, unset in CONFIG_FLAGS[group]:
        section, field = path.split(".")
        cli.field_flag(parser, getattr(config, section), field, what, flag=flag, choices=config_lib.CHOICES.get(path),
                       unset=unset)


def flag_updates(args, groups: int | None = None) -> dict:
    """{section: {field: value}} of the config flags that are set, with ``groups`` for --groups (the resolved
    count; None: the preset's)."""
    updates: dict = {}
    for flag, path, _, _ in (item for items in CONFIG_FLAGS.values() for item in items):
        value = groups if flag == "groups" else getattr(args, flag)
        if value is not None:
            section, field = path.split(".")
            updates.setdefault(section, {})[field] = value
    if updates.get("method", {}).get("reward_source") == "env":  # a success bonus applies to Eq. 13 only
        updates["method"]["success_bonus"] = 0.0
    return updates


def parse_args(argv=None):
    from efn_jax.running import cli

    p = cli.Parser(prog="train.py", description=__doc__.split("\n")[0], formatter_class=cli.DefaultsFormatter)
    config_flags(p, "main")
    run_flags(p)
    scaling_flags(p.add_argument_group("scaling out (README.md, 'Scaling out')"))
    method_flags(p.add_argument_group("ablations and baselines (config sections 'method', 'r2a', 'gcttt')"))
    args = p.parse_args(argv)
    check_ranges(p, args)
    return args


def run_flags(p) -> None:
    """What is trained on, where the run lives, and how it runs."""
    import envs
    from efn_jax import config as config_lib
    from efn_jax.running.chunks import CPU_CHUNK_ENV_STEPS

    p.add_argument("--suite", default="spatial", choices=envs.list_suites() + (envs.ALL,),
                   help=f"the task suite ({envs.ALL}: every task of every suite)")
    p.add_argument("--tasks", default=None, help="train on one task of the suite (default: all its tasks)")
    p.add_argument("--preset", default="default", choices=tuple(config_lib.PRESETS), help="the named config (paper "
                   "has the paper's shapes, for the networks and act latency; the shipped MJX suites need those of "
                   "the others)")
    p.add_argument("--physics", default="jax", help="MJX backend of the env's physics step: jax or warp (warp needs "
                   "warp-lang: pip install -e '.[warp]')")
    p.add_argument("--base", default="scripted", choices=envs.BASES, help="the frozen base policy: scripted (the "
                   "scripted controller) or bc (the shipped behaviour-cloned network, envs/bc_policy.py); eval.py "
                   "reads it from the run")
    p.add_argument("--sites", choices=("none", "train"), default="none", help="none: one fixed scene; train: every "
                   "episode at one of the training deployment sites (envs.sites: a per-site camera shift the frame "
                   "cannot reveal; use --preset sites)")
    p.add_argument("--run_dir", default=None, help="default: runs/<suite>-<preset>-s<seed>")
    p.add_argument("--bank_dir", default=None, help="offline bank directory (built if missing, reused if present; "
                   "default: <run_dir>/bank)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --run_dir")
    p.add_argument("--max_minutes", type=float, default=None,
                   help="stop training after this wall time (then checkpoint, evaluate and export as usual)")
    p.add_argument("--chunk_steps", type=int, default=None, help="actor steps per compiled chunk of an epoch: Ctrl-C "
                   "stops at a chunk boundary and the progress bar moves per chunk (default: the whole epoch on a "
                   f"GPU; on a CPU a divisor of the epoch of at most {CPU_CHUNK_ENV_STEPS} env steps)")
    p.add_argument("--horizon", type=int, default=None, help="cut every episode at this many decisions (default: "
                   "the suite's; shorter episodes make quick checks)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. --set sac.batch_size=128 (repeatable)")
    p.add_argument("--print_config", action="store_true", help="print the resolved config as JSON and exit")
    p.add_argument("--command_buffers", action="store_true", help="GPU: run the epoch's while loops as XLA command "
                   "buffers (opt-in; adds to XLA_FLAGS)")


def scaling_flags(s) -> None:
    """Devices, groups and hosts."""
    s.add_argument("--devices", default="auto", help="devices to train on: auto = all (every process's under "
                   "--distributed), or a count (the first N local devices)")
    config_flags(s, "scaling")
    s.add_argument("--distributed", action="store_true", help="multi-host: jax.distributed.initialize first")
    s.add_argument("--coordinator_address", default=os.environ.get("JAX_COORDINATOR_ADDRESS"),
                   help="host:port of process 0 (env JAX_COORDINATOR_ADDRESS; auto-detected on SLURM etc.)")
    s.add_argument("--num_processes", type=int, default=_env_int("JAX_NUM_PROCESSES"), help="env JAX_NUM_PROCESSES")
    s.add_argument("--process_id", type=int, default=_env_int("JAX_PROCESS_ID"), help="env JAX_PROCESS_ID")


def method_flags(g) -> None:
    """The learner, the ablations and the training bank's demonstrations."""
    from efn_jax import config as config_lib
    from efn_jax.running import cli

    reads = "; ".join(f"{name}: {config_lib.declaration(name).inputs.reads}" for name in config_lib.names())
    g.add_argument("--method", choices=config_lib.names(), default=config_lib.MAIN, help="the learner trained, by what "
                   f"its policy reads ({reads}); the baselines of App. B.4 train on the env reward")
    g.add_argument("--ablation", action="append", default=[], choices=tuple(config_lib.ABLATIONS), help="remove one "
                   "part of EFN (a row of the paper's ablation table; repeatable)")
    g.add_argument("--no_retrieval", action="store_true", help="ResAct-style residual on (F_t, F_t - F_{t-1}, a_{t-1}) "
                   "alone, env reward (the RESULTS.md runs; --method resact adds l and f_prop)")
    config_flags(g, "method")
    g.add_argument("--site_demos", type=int, default=None, metavar="N", help=cli.SITE_DEMOS_HELP + "; the training "
                   "sites hold 0, 1, 2, 4, ..., N of them, so that the actor meets every bank size (default: the "
                   "preset's bank)")


MAX_SEED = 2**31  # seeds and their stream offsets (efn_jax.running.offline, ...) stay below 2**32
POSITIVE = ("chunk_steps", "horizon", "num_processes")  # the numeric flags of no config field


def check_ranges(p, args) -> None:
    """Every numeric flag of no config field in its range, refused with ``p.error`` (one line, status 2); the config
    refuses a bad value of its own fields (``build_config``)."""
    if args.site_demos is not None and args.site_demos < 0:
        p.error(f"--site_demos must be >= 0, got {args.site_demos}")
    if args.max_minutes is not None and not 0 < args.max_minutes < math.inf:
        p.error(f"--max_minutes must be a positive finite number of minutes, got {args.max_minutes}")
    for name in POSITIVE:
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            p.error(f"--{name} must be positive, got {getattr(args, name)}")
    if args.seed is not None and not 0 <= args.seed < MAX_SEED:  # JAX keeps a seed's low 32 bits: no two alike
        p.error(f"--seed must be in [0, {MAX_SEED}), got {args.seed}")
    if args.process_id is not None and args.process_id < 0:
        p.error(f"--process_id must be >= 0, got {args.process_id}")
    if args.devices != "auto" and not (args.devices.isdigit() and int(args.devices) > 0):
        p.error(f"--devices must be auto or a positive count, got {args.devices!r}")


def build_config(args, groups: int | None = None):
    """The preset with the flags applied: the site demonstrations, the learner (--method, --no_retrieval), the
    ablations, the config flags (an explicit --reward overrides the learner's and the ablations'), then every
    --set."""
    from efn_jax import config as config_lib
    from efn_jax.errors import UsageError

    bank = {}
    if args.site_demos is not None:
        bank.update(source="demos", demo_levels=config_lib.demo_levels(args.site_demos))
    try:
        if args.no_retrieval and not config_lib.declaration(args.method).main:
            raise ValueError(f"--no_retrieval trains the frame-only ResAct; it cannot be combined with --method "
                             f"{args.method}")
        learner = config_lib.NO_RETRIEVAL if args.no_retrieval else args.method
        cfg = config_lib.with_learner(config_lib.get_preset(args.preset).replace(bank=bank), learner)
        if args.no_retrieval:  # the frame-only inputs, without App. B.4's state parts
            cfg = cfg.replace(method=dict(state_inputs=False))
        for name in dict.fromkeys(args.ablation):
            cfg = config_lib.ablate(cfg, name)
        return config_lib.override(cfg.replace(**flag_updates(args, groups)), args.set)
    except ValueError as e:
        raise UsageError(str(e)) from None


def print_config(args) -> int:
    import json

    from efn_jax import config as config_lib

    print(json.dumps(config_lib.to_dict(build_config(args, args.groups)), indent=1))
    return 0


COMPILATION_CACHE = "~/.cache/efn-jax/xla"


def enable_compilation_cache(jax) -> str:
    """Compiled programs are cached across runs (a second run of the same config skips most compilation), in
    ``COMPILATION_CACHE`` unless JAX_COMPILATION_CACHE_DIR names another. JAX reads that variable when it is imported,
    which the flags' parser has done: the setting is made directly. Returns the directory."""
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(COMPILATION_CACHE))
    return jax.config.jax_compilation_cache_dir


def run(args, argv) -> int:
    if args.command_buffers:  # read when the first device is set up, which comes below
        from efn_jax.running.cli import with_command_buffers

        os.environ["XLA_FLAGS"] = with_command_buffers(os.environ.get("XLA_FLAGS"))
    import jax

    enable_compilation_cache(jax)

    import envs
    from efn_jax import learners
    from efn_jax.errors import UsageError
    from efn_jax.learning.sharding import device_name, resolve_devices
    from efn_jax.running import experiment
    from efn_jax.running.interrupts import Interrupts

    if args.distributed:
        try:
            jax.distributed.initialize(coordinator_address=args.coordinator_address,
                                       num_processes=args.num_processes, process_id=args.process_id)
        except (RuntimeError, ValueError) as e:
            raise UsageError(f"--distributed: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    num_devices, groups = resolve_devices(args.devices, args.groups, args.distributed)
    cfg = build_config(args, groups)
    try:
        options = dict(sites=envs.sites.TRAIN_SITES) if args.sites == "train" else {}
        if args.horizon is not None:
            options["horizon"] = args.horizon
        spec = envs.spec(args.suite, args.tasks, args.physics, base=args.base, **options)
    except (ValueError, ImportError) as e:
        raise UsageError(str(e)) from None
    run_dir = args.run_dir or os.path.join("runs", f"{args.suite}-{cfg.name}-s{args.seed}")
    print(f"device: {device_name()}" + (f" x {num_devices}" if num_devices > 1 else ""))
    if jax.devices()[0].platform == "cpu" and cfg.name != "smoke":
        print("note: running on CPU; the default budget expects a GPU (use --preset smoke for a quick CPU run)")
    result = experiment.train(cfg, spec, run_dir, bank_dir=args.bank_dir, resume=args.resume,
                              max_minutes=args.max_minutes, num_devices=num_devices, chunk_steps=args.chunk_steps,
                              interrupts=Interrupts(exit_at_once=True),
                              command="python train.py " + " ".join(shlex.quote(a) for a in argv))
    if result.message:
        print(f"\ntrain.py: {result.message}", file=sys.stderr)
    for name, label in ((learners.TRAINED, cfg.method.learner), ("base", "base")):
        if result.eval and name in result.eval:  # the trained policy's key whichever learner trained it
            r = result.eval[name]
            print(f"eval {label:>6}: success {r['success']:.1f}% [{r['ci_low']:.1f}, {r['ci_high']:.1f}] over "
                  f"{r['episodes']} episodes, {r['steps']:.1f} steps when successful")
    if result.policy_dir:
        print(f"exported policy to {result.policy_dir}")
    return EXIT[result.status]


def main(argv=None) -> int:
    from efn_jax.running import cli

    # every flag and --set value is checked before any device or env is set up
    return cli.main("train.py", parse_args, lambda args: build_config(args, args.groups),
                    lambda args, argv: print_config(args) if args.print_config else run(args, argv), argv)


if __name__ == "__main__":
    sys.exit(main())
