"""Per-step latency and memory of the EFN actor and of ``efn_jax.act`` (paper App. C.1 "Runtime and Memory
Footprint of EFN", Table "Per-step latency of EFN variants" in App. B.3).

Parameters are float32 and cast to the compute dtype inside every call (Flax's ``param_dtype``/``dtype``);
with a bfloat16 compute dtype one extra row times the same actor with its parameters stored in bfloat16, as a
deployment would keep them.

Paper protocol: the ``paper`` preset (tokens 256x4096, latent action 4x4096, width 1024, 2-layer encoder),
batch 1, 200 timed calls after 50 warm-ups. Each timed call is one Python call of a jitted function followed by
``block_until_ready`` (dispatch included, as a Python control loop sees it); one extra row runs 200 actor steps
inside a single ``lax.scan`` to show the device-only time. Paper numbers (PyTorch, their GPU): bare policy
1.944 ms/step, 208.17 MB parameters, 2.59 MB peak activations; variants 48.96 (policy+critic), 27.89 (policy,
2-layer), 26.01 (policy, 1-layer), 43.48 ms (policy, 2-layer, 1536-d).

Banks for ``act``. With paper shapes one stored step holds 256x4096 tokens (2 MiB in bfloat16), so a bank of
1e5 or 1e6 full rows (200 GB / 2 TB) cannot exist on one GPU. ``act``'s cost is: score all N keys (N x 4096
float32 -- this part scales with N and is fully materialised at every size), instruction-filter and top-k,
then gather ONE retrieved row's tokens/action and run the actor. Gathering one row costs the same whatever
the size of the token array, so banks above ``--full-bank-max`` rows keep keys and row metadata for all N
rows but a token/action store of only ``--token-rows`` distinct rows; retrieved rows beyond it read the last
stored row (JAX clamps out-of-range gather indices). The ``bank`` column says which kind each row used, and
at the largest full size both kinds are timed so that the equivalence is measured, not assumed.

    python bench/act_latency.py --out bench/results/act_latency.json --md bench/results/act_latency.md
    python bench/act_latency.py --quick --out /tmp/act_latency.json     # CPU check of the script (smoke preset)
"""
from __future__ import annotations

import argparse
import functools
import gc
import sys

import jax
import jax.numpy as jnp

from _util import device_kind, latency_ms, write_json, write_text
from efn_jax import config as cfglib
from efn_jax.learning import networks as nets
from efn_jax.learning import residual as residual_lib
from efn_jax.learning.act import act
from efn_jax.memory.bank import ExperienceBank

PAPER = {"bare_policy_ms": 1.944, "param_mb": 208.17, "peak_activation_mb": 2.59,
         "policy_critic_2layer_ms": 48.96, "policy_2layer_ms": 27.89, "policy_1layer_ms": 26.01,
         "policy_2layer_1536d_ms": 43.48}
MB = 1e6


# ----------------------------------------------------------------------------------- measurement

def compiled_memory(jitted, args) -> dict:
    """XLA's buffer sizes for one compiled call (MB): temp = peak scratch/activations beyond args and outputs
    (empty where the backend reports none)."""
    analysis = jitted.lower(*args).compile().memory_analysis()
    if analysis is None:
        return {}
    return {"temp_mb": analysis.temp_size_in_bytes / MB, "argument_mb": analysis.argument_size_in_bytes / MB,
            "output_mb": analysis.output_size_in_bytes / MB}


def measure(name: str, jitted, args, opts, batch: int = 1, **extra) -> dict:
    row = {"case": name, "batch": batch, **extra, **compiled_memory(jitted, args),
           **latency_ms(jitted, args, opts.warmup, opts.iters)}
    row["steps_per_s"] = 1e3 * batch / row["mean_ms"]
    print(f"  {name:<44s} batch {batch:<4d} {row['mean_ms']:9.3f} ms", flush=True)
    if getattr(opts, "sink", None) is not None:
        opts.sink(row)
    return row


# ----------------------------------------------------------------------------------- inputs

def inputs(cfg, batch: int, seed: int = 0):
    """Random (tokens, latent_action, instruction); batch 1 is unbatched, as in one control step."""
    s = cfg.shapes
    lead = () if batch == 1 else (batch,)
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    return (jax.random.normal(k1, lead + s.token_shape, jnp.float32),
            0.1 * jax.random.normal(k2, lead + s.action_shape, jnp.float32),
            jax.random.normal(k3, lead + (s.instruction_dim,), jnp.float32))


@functools.partial(jax.jit, static_argnames=("cfg", "rows", "stored_rows", "slot_len", "token_dtype"))
def synthetic_bank(cfg, rows: int, stored_rows: int, slot_len: int, token_dtype: str) -> ExperienceBank:
    """A full bank of ``rows`` valid steps in rollouts of ``slot_len`` steps, with random unit keys for every
    row and a token/action store of ``stored_rows`` rows (= ``rows`` for a full bank)."""
    s = cfg.shapes
    if rows % slot_len:
        raise ValueError(f"bank rows {rows} must be a multiple of the rollout length {slot_len}")
    r = rows // slot_len
    k = jax.random.split(jax.random.key(1), 4)
    keys = jax.random.normal(k[0], (rows, s.token_dim), jnp.float32)
    keys = keys / jnp.linalg.norm(keys, axis=-1, keepdims=True)
    pool = min(stored_rows, 64)  # token content does not affect cost: tile a few distinct frames
    frames = jax.random.normal(k[1], (pool,) + s.token_shape, jnp.float32).astype(token_dtype)
    tokens = frames[jnp.arange(stored_rows) % pool]
    actions = 0.1 * jax.random.normal(k[2], (stored_rows,) + s.action_shape, jnp.float32)
    row = jnp.arange(rows, dtype=jnp.int32)
    step = row % slot_len
    slot = jnp.arange(r, dtype=jnp.int32)
    return ExperienceBank(
        keys=keys, tokens=tokens, actions=actions, executed=actions,  # no residual was executed: a_t = a0
        rollout_id=row // slot_len, step_idx=step,
        successor=jnp.where(step < slot_len - 1, row + 1, -1), valid=jnp.ones(rows, bool),
        rollout_instruction=jax.random.normal(k[3], (r, s.instruction_dim), jnp.float32),
        rollout_length=jnp.full(r, slot_len, jnp.int32), rollout_success=jnp.ones(r, bool),
        rollout_task=slot % 10, rollout_site=jnp.zeros(r, jnp.int32), rollout_valid=jnp.ones(r, bool),
        rollout_uid=slot, rollout_inserted=slot,
        task_seen=jnp.full(10, r // 10, jnp.int32), cursor=jnp.zeros((), jnp.int32),
        num_inserted=jnp.asarray(r, jnp.int32), rng=jax.random.key_data(jax.random.key(0)), slot_len=slot_len,
        num_tasks=10)


# ----------------------------------------------------------------------------------- cases

def actor_fn(cfg):
    return jax.jit(nets.Actor(cfg).apply)


def actor_critic_fn(cfg):
    """One deployment-style step of policy and twin critic on the squashed-mean action (training-time cost)."""
    actor, critic = nets.Actor(cfg), nets.TwinCritic(cfg)

    def step(params, tokens, a0, ret_tokens, ret_action):
        mean, _ = actor.apply(params["actor"], tokens, a0, ret_tokens, ret_action)
        corrected = a0 + residual_lib.deterministic(mean, residual_lib.scale(cfg))
        return corrected, critic.apply(params["critic"], tokens, ret_tokens, corrected, ret_action)
    return jax.jit(step)


def actor_scan_fn(cfg, steps: int):
    """``steps`` actor calls inside one jit. Each step's tokens and action depend on the previous output, so XLA
    cannot hoist the (input-invariant) MAP pooling out of the loop."""
    actor = nets.Actor(cfg)

    def loop(params, tokens, a0, ret_tokens, ret_action):
        def body(carry, _):
            frame, a = carry
            mean, _ = actor.apply(params, frame, a, ret_tokens, ret_action)
            return (frame + 1e-3 * jnp.mean(mean), a + 1e-3 * mean), None
        return jax.lax.scan(body, (tokens, a0), None, length=steps)[0]
    return jax.jit(loop)


def network_cases(cfg, opts) -> list[dict]:
    rows, (tokens, a0, _) = [], inputs(cfg, 1)
    variants = [("actor (policy only), {n}-layer enc", dict(encoder_layers=n)) for n in (2, 1)]
    variants.append((f"actor, 2-layer enc, {int(1.5 * cfg.network.width)}-d",
                     dict(encoder_layers=2, width=int(1.5 * cfg.network.width))))
    for label, net in variants:
        variant = cfg.replace(network=net)
        params = nets.init_params(variant, jax.random.key(0))
        name = label.format(n=net["encoder_layers"])
        rows.append(measure(name, actor_fn(variant), (params["actor"], tokens, a0, tokens, a0), opts))
        if net == dict(encoder_layers=2) and jnp.dtype(cfg.network.dtype) != jnp.float32:
            cast = jax.tree.map(lambda x: x.astype(cfg.network.dtype), params["actor"])
            rows.append(measure(f"{name}, params stored in {cfg.network.dtype}", actor_fn(variant),
                                (cast, tokens, a0, tokens, a0), opts))
            del cast
        if net == dict(encoder_layers=2):
            rows.append(measure("actor + twin critic, 2-layer enc", actor_critic_fn(variant),
                                (params, tokens, a0, tokens, a0), opts))
            scan = measure(f"actor, {opts.iters} steps in one lax.scan (per step)", actor_scan_fn(variant, opts.iters),
                           (params["actor"], tokens, a0, tokens, a0), opts._replace_iters(3))
            for key in ("mean_ms", "median_ms", "p90_ms", "min_ms"):
                scan[key] /= opts.iters
            scan["steps_per_s"] *= opts.iters
            print(f"  {'  = per step':<44s} batch 1    {scan['mean_ms']:9.3f} ms", flush=True)
            rows.append(scan)
            b_tok, b_a0, _ = inputs(cfg, opts.throughput_batch)
            rows.append(measure("actor throughput", actor_fn(variant),
                                (params["actor"], b_tok, b_a0, b_tok, b_a0), opts, batch=opts.throughput_batch))
        del params
    return rows


def act_cases(cfg, params, opts) -> list[dict]:
    fn = jax.jit(functools.partial(act, config=cfg, deterministic=True))
    rows = []
    largest_full = max([n for n in opts.bank_sizes if n <= opts.full_bank_max], default=None)
    for size in opts.bank_sizes:
        kinds = ["full", "keys"] if size == largest_full else ["full"] if size <= opts.full_bank_max else ["keys"]
        for kind in kinds:
            stored = size if kind == "full" else min(opts.token_rows, size)
            bank = synthetic_bank(cfg, size, stored, opts.slot_len, opts.token_dtype)
            label = "full" if kind == "full" else f"keys + {stored} token rows"
            tokens, a0, instr = inputs(cfg, 1)
            rows.append(measure(f"act(), bank {size:,} rows", fn, (params, bank, tokens, a0, instr,
                                                                    jax.random.key(0)), opts, bank=label))
            if size == max(opts.bank_sizes) and kind == kinds[-1]:
                b_tok, b_a0, b_instr = inputs(cfg, opts.throughput_batch)
                rows.append(measure(f"act() throughput, bank {size:,} rows", fn,
                                    (params, bank, b_tok, b_a0, b_instr, jax.random.key(0)), opts,
                                    batch=opts.throughput_batch, bank=label))
            del bank
            gc.collect()
    return rows


# ----------------------------------------------------------------------------------- report

def param_report(cfg) -> dict:
    shapes = nets.abstract_params(cfg)
    out = {}
    for part in ("actor", "critic"):
        tree = shapes[part]
        out[part] = {"count": nets.param_count(tree), "f32_mb": nets.param_bytes(tree, jnp.float32) / MB,
                     "bf16_mb": nets.param_bytes(tree, jnp.bfloat16) / MB}
    return out


def table(result: dict) -> str:
    head = (f"EFN latency on {result['device']} ({result['platform']}, jax {result['jax']}), preset "
            f"{result['preset']}, compute dtype {result['dtype']}, {result['iters']} timed calls after "
            f"{result['warmup']} warm-ups\n\n")
    lines = ["| case | batch | bank | mean ms | median ms | p90 ms | steps/s | temp MB |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result["cases"]:
        lines.append(f"| {r['case']} | {r['batch']} | {r.get('bank', '')} | {r['mean_ms']:.3f} | "
                     f"{r['median_ms']:.3f} | {r['p90_ms']:.3f} | {r['steps_per_s']:.0f} | "
                     f"{r.get('temp_mb', float('nan')):.2f} |")
    p = result["params"]
    tail = (f"\n\nActor parameters: {p['actor']['count']:,} = {p['actor']['f32_mb']:.2f} MB float32 / "
            f"{p['actor']['bf16_mb']:.2f} MB bfloat16 (paper: {PAPER['param_mb']} MB); twin critic "
            f"{p['critic']['count']:,} = {p['critic']['f32_mb']:.2f} MB float32. Peak device memory "
            f"{result.get('peak_device_mb', float('nan')):.0f} MB. Paper (PyTorch): bare policy "
            f"{PAPER['bare_policy_ms']} ms/step, peak activations {PAPER['peak_activation_mb']} MB.")
    return head + "\n".join(lines) + tail


class Options(argparse.Namespace):
    def _replace_iters(self, iters: int) -> "Options":
        new = Options(**vars(self))
        new.iters, new.warmup = iters, 1
        return new


def parse_args(argv=None) -> Options:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke preset, small banks, few calls (CPU check)")
    p.add_argument("--preset", default=None, help="config preset (default: paper; smoke with --quick)")
    p.add_argument("--dtype", default=None, help="compute dtype override (the paper preset uses bfloat16)")
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--iters", type=int, default=None)
    p.add_argument("--bank-sizes", default=None, help="comma-separated row counts (default 1e4,1e5,1e6)")
    p.add_argument("--full-bank-max", type=float, default=None, help="largest bank built with all its tokens")
    p.add_argument("--token-rows", type=int, default=None, help="token store of the larger (keys) banks")
    p.add_argument("--slot-len", type=int, default=None, help="steps per stored rollout")
    p.add_argument("--token-dtype", default="bfloat16", help="dtype of stored bank tokens")
    p.add_argument("--throughput-batch", type=int, default=None)
    p.add_argument("--skip-act", action="store_true", help="only the network cases")
    p.add_argument("--skip-networks", action="store_true", help="only the act() cases")
    p.add_argument("--out", default=None, help="write the results as JSON")
    p.add_argument("--md", default=None, help="write the table as Markdown")
    opts = p.parse_args(argv, namespace=Options())
    quick = opts.quick
    defaults = dict(preset="smoke" if quick else "paper", warmup=3 if quick else 50, iters=10 if quick else 200,
                    bank_sizes="256,4096" if quick else "1e4,1e5,1e6", full_bank_max=256 if quick else 1e4,
                    token_rows=64 if quick else 1024, slot_len=32 if quick else 250,
                    throughput_batch=8 if quick else 256)
    for key, value in defaults.items():
        if getattr(opts, key) is None:
            setattr(opts, key, value)
    opts.bank_sizes = [int(float(x)) for x in str(opts.bank_sizes).split(",") if x]
    opts.full_bank_max = int(opts.full_bank_max)
    return opts


def main(argv=None) -> dict:
    opts = parse_args(argv)
    cfg = cfglib.get_preset(opts.preset)
    if opts.dtype:
        cfg = cfg.replace(network=dict(dtype=opts.dtype))
    device = jax.devices()[0]
    result = {"device": device_kind(), "platform": device.platform, "jax": jax.__version__,
              "preset": cfg.name, "dtype": cfg.network.dtype, "warmup": opts.warmup, "iters": opts.iters,
              "params": param_report(cfg), "paper": PAPER, "cases": []}
    print(f"{result['device']}: preset {cfg.name}, dtype {cfg.network.dtype}", flush=True)
    opts.sink = lambda row: (result["cases"].append(row), write_json(opts.out, result))  # partial results survive
    if not opts.skip_networks:
        network_cases(cfg, opts)
    if not opts.skip_act:
        params = nets.init_actor(cfg, jax.random.key(0))
        act_cases(cfg, params, opts)
    stats = device.memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        result["peak_device_mb"] = stats["peak_bytes_in_use"] / MB
    text = table(result)
    print("\n" + text)
    write_json(opts.out, result)
    write_text(opts.md, text)
    return result


if __name__ == "__main__":
    main()
    sys.exit(0)
