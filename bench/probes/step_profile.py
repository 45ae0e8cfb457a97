"""Where one EFN training actor step spends its GPU time: a profiler trace of whole jitted training epochs
(``Trainer.epoch``, the default preset, as bench/train_throughput.py times it), its kernels summed per part of
the step. The parts are the ``jax.named_scope`` names of ``efn_jax.running.trainer`` and ``efn_jax.learning.sac`` (base_policy,
retrieval, actor, env_step, reward, replay_insert; grad_steps split into replay_sample, policy_forward, critic_target,
critic_update, actor_update, target_update, with their optimizer updates apart), read from each kernel's XLA
op name in the compiled program.

    python bench/probes/step_profile.py --num_envs 256 --out $OUT/profile.json --md $OUT/profile.md \
        --trace_dir $OUT/trace
    python bench/probes/step_profile.py --quick --out /tmp/profile.json   # CPU check (no GPU kernels to count)

Reported per actor step: the untraced wall time, the kernels launched, their summed time (GPU busy), and per part
kernels and time. Kernel time below the wall time is GPU idle (launch gaps, host work).
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, scratch_dir, write_json, write_text  # noqa: E402

STEP_PARTS = ("base_policy", "retrieval", "actor", "env_step", "reward", "replay_insert")
GRAD_PARTS = ("replay_sample", "policy_forward", "critic_target", "critic_update", "actor_update", "target_update")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num_envs", type=int, default=256)
    p.add_argument("--suite", default="spatial")
    p.add_argument("--preset", default="default")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--steps_per_epoch", type=int, default=10)
    p.add_argument("--warmup_epochs", type=int, default=3, help="untraced epochs first (the replay then holds a batch)")
    p.add_argument("--timed_epochs", type=int, default=5, help="untraced timed epochs (wall time per actor step)")
    p.add_argument("--traced_epochs", type=int, default=2)
    p.add_argument("--bank_dir", default=None)
    p.add_argument("--trace_dir", default=None, help="where the profiler writes (default: a temporary dir); the "
                   "compiled epoch's HLO goes there too, as epoch_hlo.txt.gz")
    p.add_argument("--hlo", default=None, metavar="PATH.txt.gz", help="also write the compiled epoch's HLO here "
                   "(what the unnamed kernels, e.g. command-buffer copies, come from can be read off it later)")
    p.add_argument("--quick", action="store_true", help="smoke preset, 8 envs (CPU check)")
    p.add_argument("--out", default=None)
    p.add_argument("--md", default=None)
    args = p.parse_args(argv)
    if args.quick:
        args.preset, args.num_envs, args.steps_per_epoch = "smoke", 8, 3
        args.warmup_epochs, args.timed_epochs, args.traced_epochs = 1, 1, 1
    return args


def op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> its ``op_name`` metadata, from the compiled program's text (names also with '_' for '.',
    as kernels are named)."""
    table = {}
    for m in re.finditer(r"%([\w.\-]+) = [^\n]*?op_name=\"([^\"]*)\"", hlo_text):
        name, op = m.group(1), m.group(2)
        table[name] = op
        table[name.replace(".", "_").replace("-", "_")] = op
    return table


def part_of(op_name: str) -> str:
    """The step part a kernel belongs to, from the named scopes in its op name."""
    words = set(re.findall(r"\w+", op_name))
    for part in GRAD_PARTS:
        if part in words:
            return f"grad_steps/{part}" + ("/optimizer" if "optimizer" in words else "")
    if "grad_steps" in words:
        return "grad_steps/other"
    for part in STEP_PARTS:
        if part in words:
            return part
    return "other"


def kernel_events(trace: dict):
    """(name, hlo_op, ts, dur, stream) of the kernels on the GPU streams of a Chrome-format trace."""
    procs, threads = {}, {}
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            procs[ev["pid"]] = ev.get("args", {}).get("name", "")
        elif ev.get("ph") == "M" and ev.get("name") == "thread_name":
            threads[(ev["pid"], ev.get("tid"))] = ev.get("args", {}).get("name", "")
    gpu = {pid for pid, name in procs.items() if "GPU" in name or "gpu" in name}
    out = []
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") != "X" or ev.get("pid") not in gpu:
            continue
        if not threads.get((ev["pid"], ev.get("tid")), "").startswith("Stream"):
            continue
        args = ev.get("args", {})
        out.append((ev.get("name", ""), args.get("hlo_op", ""), float(ev["ts"]), float(ev.get("dur", 0.0)),
                    threads.get((ev["pid"], ev.get("tid")), "")))
    return out, sorted(set(procs.values())), sorted(set(threads.values()))


def busy_time(events) -> float:
    """Length of the union of the kernels' intervals (us)."""
    total, end = 0.0, -1e30
    for _, _, ts, dur, _ in sorted(events, key=lambda e: e[2]):
        if ts >= end:
            total += dur
            end = ts + dur
        elif ts + dur > end:
            total += ts + dur - end
            end = ts + dur
    return total


def summarise(events, names: dict, actor_steps: int) -> dict:
    parts = collections.defaultdict(lambda: [0, 0.0])
    kernels = collections.defaultdict(lambda: [0, 0.0, ""])
    unmatched = 0
    streams = collections.defaultdict(lambda: [0, 0.0])
    for name, hlo_op, _, dur, stream in events:
        streams[stream][0] += 1
        streams[stream][1] += dur
        op = names.get(hlo_op) or names.get(name)
        if op is None:
            unmatched += 1
            op = ""
        part = part_of(op)
        parts[part][0] += 1
        parts[part][1] += dur
        k = kernels[name]
        k[0] += 1
        k[1] += dur
        k[2] = part
    per = lambda x: x / actor_steps
    return dict(
        kernels_per_step=per(len(events)), kernel_ms_per_step=per(sum(e[3] for e in events)) / 1e3,
        busy_ms_per_step=per(busy_time(events)) / 1e3, unmatched_kernels=unmatched,
        streams={k: dict(kernels=per(c), ms=per(t) / 1e3) for k, (c, t) in sorted(streams.items())},
        parts={p: dict(kernels=per(c), ms=per(t) / 1e3) for p, (c, t) in sorted(parts.items(), key=lambda kv: -kv[1][1])},
        top_kernels=[dict(name=n, part=v[2], calls_per_step=per(v[0]), ms_per_step=per(v[1]) / 1e3)
                     for n, v in sorted(kernels.items(), key=lambda kv: -kv[1][1])[:40]])


def load_trace(trace_dir: str) -> dict:
    files = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz")), key=os.path.getmtime)
    if not files:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}/plugins/profile")
    with gzip.open(files[-1], "rb") as f:
        return json.load(f)


def measure(args) -> dict:
    import tempfile

    import jax

    import envs
    from efn_jax import config as config_lib
    from efn_jax.running import experiment

    n, steps = args.num_envs, args.steps_per_epoch
    cfg = config_lib.get_preset(args.preset)
    cfg = config_lib.override(cfg.replace(train=dict(num_envs=n, steps_per_epoch=steps)), args.set)
    bank_dir = args.bank_dir or (os.path.join(scratch_dir("efn-profile-bank-"), "bank") if args.quick else None)
    spec = envs.spec(args.suite)
    bank, _ = experiment.offline_bank(cfg, spec, bank_dir)
    trainer, bank, _ = experiment.make_trainer(cfg, spec, bank)
    carry = jax.jit(trainer.init)(trainer.replicate(jax.random.key(cfg.train.seed)), bank)
    t0 = time.perf_counter()
    epoch = experiment.jit_epoch(trainer).lower(carry, bank, steps).compile()
    compile_s = time.perf_counter() - t0
    hlo = epoch.as_text()
    names = op_names(hlo)
    hlo_paths = [args.hlo, args.trace_dir and os.path.join(args.trace_dir, "epoch_hlo.txt.gz")]
    for path in filter(None, hlo_paths):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with gzip.open(path, "wt") as f:
            f.write(hlo)
    trace_dir = args.trace_dir or tempfile.mkdtemp(prefix="efn-trace-")
    carry, metrics, step_ms, traced_step_ms = run_epochs(args, epoch, carry, bank, trace_dir)
    events, procs, threads = kernel_events(load_trace(trace_dir))
    out = dict(device=device_name(), num_envs=n, preset=args.preset, overrides=args.set, steps_per_epoch=steps,
               batch_size=cfg.sac.batch_size, updates_per_step=cfg.sac.updates_per_step, compile_s=compile_s,
               step_ms=step_ms, traced_step_ms=traced_step_ms, updating=float(metrics["updating"]),
               trace_processes=procs, trace_threads=threads[:20], xla_flags=os.environ.get("XLA_FLAGS", ""))
    out.update(summarise(events, names, args.traced_epochs * steps))
    return out


def run_epochs(args, epoch, carry, bank, trace_dir=None):
    """Warm-up, timed and (with ``trace_dir``) traced epochs: (carry, metrics, ms per actor step untraced, traced)."""
    import jax

    steps = args.steps_per_epoch
    for _ in range(args.warmup_epochs):
        carry, metrics = epoch(carry, bank)
    jax.block_until_ready(metrics)
    t0 = time.perf_counter()
    for _ in range(args.timed_epochs):
        carry, metrics = epoch(carry, bank)
        jax.device_get(metrics)
    step_ms = 1e3 * (time.perf_counter() - t0) / (args.timed_epochs * steps)
    t0 = time.perf_counter()
    if trace_dir is None:
        for _ in range(args.traced_epochs):
            carry, metrics = epoch(carry, bank)
        jax.device_get(metrics)
    else:
        with jax.profiler.trace(trace_dir):
            for _ in range(args.traced_epochs):
                carry, metrics = epoch(carry, bank)
                jax.device_get(metrics)
    return carry, metrics, step_ms, 1e3 * (time.perf_counter() - t0) / (args.traced_epochs * steps)


def markdown(r: dict) -> str:
    lines = [f"**EFN actor step, GPU kernels by part** — {r['device']}, {r['num_envs']} envs, preset `{r['preset']}` "
             f"(batch {r['batch_size']}, {r['updates_per_step']} gradient steps per actor step)", "",
             f"- wall per actor step {r['step_ms']:.2f} ms untraced ({r['traced_step_ms']:.2f} traced); kernels "
             f"{r['kernels_per_step']:.0f} per step, {r['kernel_ms_per_step']:.2f} ms summed, "
             f"{r['busy_ms_per_step']:.2f} ms GPU busy ({100 * r['busy_ms_per_step'] / r['traced_step_ms']:.0f}% of "
             f"the traced wall); kernels not matched to an op name: {r['unmatched_kernels']}",
             "- kernels per stream: " + "; ".join(f"{k}: {v['kernels']:.0f} kernels, {v['ms']:.2f} ms"
                                                  for k, v in r["streams"].items()), ""]
    lines += ["| part | kernels / step | ms / step | % of kernel time | us / kernel |", "|---|---|---|---|---|"]
    total = max(r["kernel_ms_per_step"], 1e-12)
    for part, v in r["parts"].items():
        lines.append(f"| {part} | {v['kernels']:.1f} | {v['ms']:.3f} | {100 * v['ms'] / total:.1f} | "
                     f"{1e3 * v['ms'] / max(v['kernels'], 1e-12):.1f} |")
    lines += ["", "| top kernels | part | calls / step | ms / step |", "|---|---|---|---|"]
    for k in r["top_kernels"][:25]:
        lines.append(f"| `{k['name'][:60]}` | {k['part']} | {k['calls_per_step']:.1f} | {k['ms_per_step']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    result = measure(args)
    text = markdown(result)
    print(text)
    write_json(args.out, result)
    write_text(args.md, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
