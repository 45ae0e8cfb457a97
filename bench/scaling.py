"""Data-parallel scaling: EFN training SPS at a fixed number of envs per device on 1, 2 and 4 devices of
one host, and the scaling efficiency SPS_N / (N * SPS_1), in ONE command.

    python bench/scaling.py --out bench/results/scaling.json --md bench/results/scaling.md      # multi-GPU host
    python bench/scaling.py --devices 1,2,4,8 --envs_per_device 4096 --out R.json --md R.md
    python bench/scaling.py --quick --out /tmp/scaling.json   # CPU check: 2 fake devices (XLA_FLAGS), smoke preset

Weak scaling: N devices train N data-parallel groups (``efn_jax.running.parallel``, one group per device), each of
``--envs_per_device`` envs with the preset's batch per gradient step and replay capacity, so every device does the
same work at every N (global num_envs, batch and replay are N times the preset's). Each N runs in its own
subprocess (a fresh process and device memory), on a mesh over its first N devices (``--isolate cuda``: with
CUDA_VISIBLE_DEVICES=0..N-1 instead). In each: the offline bank of ``efn_jax.running.experiment.offline_bank`` (built by
the first child, reused by the others), the trainer of ``experiment.make_trainer`` over N devices, its
``experiment.jit_epoch`` compiled ahead of time (compile time reported apart), one untimed warm-up epoch (the
replay then holds a batch, so every timed actor step runs its gradient steps), then whole epochs timed for
``--seconds``, each followed by the host read of its metrics as in ``experiment.train``. SPS = env decision steps
summed over all envs per second.

The JSON (``--out``, rewritten after every N) holds every number and the card names of the devices used; the
Markdown (``--md``) the table. A device count whose child fails is reported as an error row and the script exits
with status 1.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from _util import CACHE_DIR, fmt, use_compilation_cache, write_json, write_text

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n")[:2]),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--devices", default=None, help="comma-separated device counts (default 1,2,4; quick: 1,2)")
    p.add_argument("--envs_per_device", type=int, default=None, help="envs per device (default 4096; quick: 2)")
    p.add_argument("--suite", default="spatial")
    p.add_argument("--preset", default=None, help="EFN preset (default: default; quick: smoke)")
    p.add_argument("--steps_per_epoch", type=int, default=None, help="actor steps per jitted epoch (default: the "
                   "preset's)")
    p.add_argument("--seconds", type=float, default=None, help="timed seconds per device count (default 20; quick 1)")
    p.add_argument("--bank_placement", choices=("auto", "replicated", "sharded"), default="auto")
    p.add_argument("--bank_dir", default=None, help="offline bank (default: experiment.offline_bank's "
                   "runs/banks/...; quick: a temporary dir)")
    p.add_argument("--rollouts_per_task", type=int, default=None, help="offline bank rollouts per task (default: "
                   "the preset's; quick: 1)")
    p.add_argument("--isolate", choices=("mesh", "cuda"), default="mesh",
                   help="mesh: a mesh over the first N devices; cuda: CUDA_VISIBLE_DEVICES=0..N-1 per child")
    p.add_argument("--cache_dir", default=CACHE_DIR, help="persistent compilation cache ('' to disable)")
    p.add_argument("--timeout", type=float, default=1800, help="seconds per child")
    p.add_argument("--quick", action="store_true", help="CPU end-to-end check with fake devices and tiny sizes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON results path")
    p.add_argument("--md", default=None, help="Markdown table path")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--child_out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    q = args.quick
    args.devices = [int(x) for x in (args.devices or ("1,2" if q else "1,2,4")).split(",") if x.strip()]
    args.envs_per_device = args.envs_per_device or (2 if q else 4096)
    args.preset = args.preset or ("smoke" if q else "default")
    args.seconds = args.seconds if args.seconds is not None else (1.0 if q else 20.0)
    if q and args.rollouts_per_task is None:
        args.rollouts_per_task = 1
    if any(n <= 0 for n in args.devices) or args.envs_per_device <= 0 or args.seconds <= 0:
        p.error("--devices, --envs_per_device and --seconds must be positive")
    return args


def config_for(args, n: int):
    """The preset with n groups of ``envs_per_device`` envs, each with the preset's batch and replay."""
    from efn_jax import config as config_lib

    cfg = config_lib.get_preset(args.preset)
    train = dict(num_envs=n * args.envs_per_device, groups=n, seed=args.seed, bank_placement=args.bank_placement)
    if args.steps_per_epoch:
        train["steps_per_epoch"] = args.steps_per_epoch
    sac = dict(batch_size=n * cfg.sac.batch_size, replay_capacity=n * cfg.sac.replay_capacity)
    bank = dict(rollouts_per_task=args.rollouts_per_task) if args.rollouts_per_task else {}
    return cfg.replace(train=train, sac=sac, bank=bank)


# ----------------------------------------------------------------------------------------------- child: one N
def measure(args, n: int) -> dict:
    import jax

    import envs
    from efn_jax.running import experiment
    from efn_jax.learning.sharding import tree_nbytes

    if n > jax.device_count():
        raise RuntimeError(f"{n} devices asked, {jax.device_count()} available")
    cfg = config_for(args, n)
    spec = envs.spec(args.suite)
    t0 = time.perf_counter()
    bank, bank_dir = experiment.offline_bank(cfg, spec, args.bank_dir)
    bank_s = time.perf_counter() - t0
    trainer, placed, placement = experiment.make_trainer(cfg, spec, bank, num_devices=n)
    mesh = trainer.mesh
    t0 = time.perf_counter()
    carry = jax.block_until_ready(jax.jit(trainer.init)(trainer.replicate(jax.random.key(cfg.train.seed)), placed))
    init_s = time.perf_counter() - t0
    steps = cfg.train.steps_per_epoch
    t0 = time.perf_counter()
    epoch = experiment.jit_epoch(trainer).lower(carry, placed, steps).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    carry, metrics = epoch(carry, placed)
    jax.block_until_ready(metrics)
    warm_s = time.perf_counter() - t0
    times, last = [], None
    while not times or (sum(times) < args.seconds and len(times) < 200):
        t0 = time.perf_counter()
        carry, metrics = epoch(carry, placed)
        last = {k: float(v) for k, v in jax.device_get(metrics).items()}  # host sync, as experiment.train does
        times.append(time.perf_counter() - t0)
    num_envs = cfg.train.num_envs
    sps = num_envs * steps * len(times) / sum(times)
    devices = list(mesh.devices.flat)
    return dict(devices=n, device_kinds=[getattr(d, "device_kind", d.platform) for d in devices],
                platform=devices[0].platform, num_envs=num_envs, envs_per_device=args.envs_per_device, groups=n,
                batch_per_group=cfg.sac.batch_size // n, updates_per_step=cfg.sac.updates_per_step,
                replay_per_group=cfg.sac.replay_capacity // n, steps_per_epoch=steps, sps=sps, sps_per_device=sps / n,
                sps_median_epoch=num_envs * steps / statistics.median(times), timed_epochs=len(times), epoch_s=times,
                warmup_epoch_s=warm_s, compile_s=compile_s, init_s=init_s, bank_s=bank_s, bank_dir=bank_dir,
                bank_placement=placement, bank_mib=tree_nbytes(bank) / 2**20, updating=last["updating"],
                grad_steps=last["grad_steps"], env_steps=last["env_steps"], jax=jax.__version__)


def child_main(args) -> int:
    """Measures one device count and writes its row to ``--child_out``; a failure raises (non-zero exit status),
    which the parent reports."""
    use_compilation_cache(args.cache_dir)
    write_json(args.child_out, measure(args, args.child))
    return 0


# ----------------------------------------------------------------------------------------------- parent
def child_env(args, n: int) -> dict:
    env = dict(os.environ)
    if args.quick:
        flags = env.get("XLA_FLAGS", "")
        env["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={max(args.devices)}").strip()
        env["JAX_PLATFORMS"] = "cpu"
    if args.isolate == "cuda":
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in range(n))
    return env


def child_argv(args, n: int, out: str) -> list[str]:
    argv = [sys.executable, os.path.abspath(__file__), "--child", str(n), "--child_out", out,
            "--envs_per_device", str(args.envs_per_device), "--suite", args.suite, "--preset", args.preset,
            "--seconds", str(args.seconds), "--bank_placement", args.bank_placement, "--cache_dir", args.cache_dir,
            "--seed", str(args.seed)]
    for name in ("steps_per_epoch", "bank_dir", "rollouts_per_task"):
        if getattr(args, name) is not None:
            argv += [f"--{name}", str(getattr(args, name))]
    return argv


def efficiency(rows: list[dict]) -> None:
    """Adds SPS_N / (N * SPS_1) and the speed-up SPS_N / SPS_1 to every measured row (needs the N = 1 row)."""
    base = next((r for r in rows if r.get("devices") == 1 and "sps" in r), None)
    for r in rows:
        ok = base is not None and "sps" in r
        r["speedup"] = r["sps"] / base["sps"] if ok else None
        r["efficiency"] = r["sps"] / (r["devices"] * base["sps"]) if ok else None


def table(result: dict) -> str:
    rows = result["rows"]
    cards = sorted({k for r in rows for k in r.get("device_kinds", [])})
    lines = [f"**Data-parallel scaling** — {', '.join(cards) or '?'}, jax {result.get('jax', '?')}, suite "
             f"`{result['suite']}`, preset `{result['preset']}`, {result['envs_per_device']} envs per device"
             + (" (CPU check with fake devices: NOT a GPU measurement)" if result["quick"] else ""), "",
             "| devices | cards | num_envs | batch / group | training SPS | SPS / device | speed-up | scaling efficiency "
             "| bank | compile s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['devices']} | error: {r['error']} |" + " |" * 8)
            continue
        kinds = ", ".join(f"{r['device_kinds'].count(k)}x {k}" for k in sorted(set(r["device_kinds"])))
        lines.append("| " + " | ".join([str(r["devices"]), kinds, fmt(r["num_envs"]), str(r["batch_per_group"]),
                                        fmt(r["sps"]), fmt(r["sps_per_device"]), fmt(r["speedup"]),
                                        fmt(r["efficiency"]), r["bank_placement"], fmt(r["compile_s"])]) + " |")
    lines += ["", "- Weak scaling: one data-parallel group per device, each with the same envs, batch per gradient step "
              "and replay capacity; gradients averaged over the groups every step (efn_jax.running.parallel).",
              "- SPS = env decision steps summed over all envs per second, whole jitted epochs after a warm-up epoch, "
              "each followed by the host read of its metrics; compile excluded.",
              "- scaling efficiency = SPS_N / (N * SPS_1)."]
    return "\n".join(lines)


def save(args, result: dict) -> None:
    efficiency(result["rows"])
    write_json(args.out, result)
    write_text(args.md, table(result))


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.child is not None:
        return child_main(args)
    if args.quick and args.bank_dir is None:
        args.bank_dir = os.path.join(tempfile.mkdtemp(prefix="efn-scaling-bank-"), "bank")
    result = dict(suite=args.suite, preset=args.preset, envs_per_device=args.envs_per_device, quick=args.quick,
                  args={k: v for k, v in vars(args).items() if k not in ("child", "child_out")}, rows=[])
    print(f"scaling: devices {args.devices}, {args.envs_per_device} envs per device, preset {args.preset}, "
          f"{args.seconds:g} s per measurement", flush=True)
    with tempfile.TemporaryDirectory(prefix="efn-scaling-") as tmp:
        for n in args.devices:
            out = os.path.join(tmp, f"{n}.json")
            t0 = time.perf_counter()
            print(f"[{time.strftime('%H:%M:%S')}] {n} device(s) ...", flush=True)
            try:
                proc = subprocess.run(child_argv(args, n, out), env=child_env(args, n), cwd=REPO,
                                      timeout=args.timeout)
                if proc.returncode:
                    row = {"devices": n, "error": f"child exited with status {proc.returncode} (traceback above)"}
                else:
                    with open(out) as f:
                        row = json.load(f)
            except subprocess.TimeoutExpired:
                row = {"devices": n, "error": f"child ran past --timeout {args.timeout:g} s"}
            row["wall_s"] = time.perf_counter() - t0
            result["rows"].append(row)
            result.setdefault("jax", row.get("jax"))
            save(args, result)
            print(f"    {n}: " + (row["error"] if "error" in row else
                                  f"sps {fmt(row['sps'])} ({fmt(row['sps_per_device'])} per device), bank "
                                  f"{row['bank_placement']}, compile {row['compile_s']:.1f}s"), flush=True)
    save(args, result)
    print()
    print(table(result))
    return 0 if all("error" not in r for r in result["rows"]) else 1


if __name__ == "__main__":
    sys.exit(main())
