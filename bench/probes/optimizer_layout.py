"""One SAC gradient step (``sac.sgd_step``) with Adam per parameter leaf and with ``sac.flat_optimizer`` (Adam over
one concatenated vector per network): the compiled step's kernels (top-level fusions and other ops of its entry
computation, read off the optimised HLO), its median wall time, and how far the parameters of the two settings drift
apart over a few identical steps.

    python bench/probes/optimizer_layout.py --md bench/results/optimizer_layout_cpu_run2.md --reps 20   # any backend
    python bench/probes/optimizer_layout.py --quick --out /tmp/optimizer_layout.json   # smoke preset, a check
"""
from __future__ import annotations

import argparse
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import device_name, table, time_fn, write_json, write_text  # noqa: E402
from efn_jax import config as config_lib  # noqa: E402
from efn_jax.learning import sac  # noqa: E402
from efn_jax.learning.networks import Context  # noqa: E402

ENTRY_OP = re.compile(r"^\s*(?:ROOT )?%\S+ = .*? ([a-z][a-z0-9\-]*)\(")


def entry_ops(hlo_text: str) -> dict:
    """Opcode counts of the entry computation (each fusion there is one kernel on GPU)."""
    counts, inside = {}, False
    for line in hlo_text.splitlines():
        if line.startswith("ENTRY "):
            inside = True
        elif inside and line.startswith("}"):
            break
        elif inside and (m := ENTRY_OP.match(line)):
            counts[m.group(1)] = counts.get(m.group(1), 0) + 1
    return counts


def random_inputs(cfg, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    s = cfg.shapes
    f = lambda *shape: jnp.asarray(rng.normal(size=(batch, *shape)).astype(np.float32))
    ctx = Context(f(*s.token_shape), f(*s.action_shape), f(*s.token_shape), f(*s.action_shape))
    nxt = Context(f(*s.token_shape), f(*s.action_shape), f(*s.token_shape), f(*s.action_shape))
    ones = jnp.ones(batch)
    transition = sac.Transition(
        tokens=ctx.tokens, next_tokens=nxt.tokens, base_action=ctx.base_action, next_base_action=nxt.base_action,
        residual=jnp.asarray(rng.uniform(-0.4, 0.4, size=(batch, *s.action_shape)).astype(np.float32)),
        prev_tokens=ctx.tokens, prev_action=ctx.base_action, row=jnp.zeros(batch), next_row=jnp.zeros(batch),
        reward=jnp.asarray(rng.normal(size=batch).astype(np.float32)), discount=ones, mask=ones,
        success=jnp.zeros(batch), task_id=jnp.zeros(batch))
    return ctx, nxt, transition


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=None, help="default: default (quick: smoke)")
    p.add_argument("--steps", type=int, default=None, help="identical steps for the parameter comparison "
                   "(default 3; quick: 2)")
    p.add_argument("--reps", type=int, default=None, help="timed calls (default 10; quick: 2)")
    p.add_argument("--quick", action="store_true", help="smoke preset, few calls: a check of the script")
    p.add_argument("--out", "--json", dest="out", default=None, help="JSON output")
    p.add_argument("--md", default=None, help="Markdown output")
    args = p.parse_args(argv)
    q = args.quick
    args.preset = args.preset or ("smoke" if q else "default")
    args.steps = args.steps or (2 if q else 3)
    args.reps = args.reps or (2 if q else 10)

    base = config_lib.get_preset(args.preset)
    batches = [random_inputs(base, base.sac.batch_size, seed) for seed in range(args.steps)]
    rows, final = [], {}
    for flat in (False, True):
        cfg = base.replace(sac=dict(flat_optimizer=flat))
        state = jax.jit(sac.init_training_state, static_argnums=0)(cfg, jax.random.key(0))
        # one compile serves the kernel count, the timing and the steps
        step = jax.jit(lambda st, c, n, b, cfg=cfg: sac.sgd_step(cfg, st, c, n, b)).lower(state, *batches[0]).compile()
        ops = entry_ops(step.as_text())
        ms = time_fn(step, state, *batches[0], reps=args.reps)
        for ctx, nxt, batch in batches:
            state, _ = step(state, ctx, nxt, batch)
        final[flat] = state
        rows.append(dict(optimizer="flat (optax.flatten)" if flat else "per leaf", fusions=ops.get("fusion", 0),
                         entry_ops=sum(ops.values()), step_ms=ms,
                         opt_state_leaves=len(jax.tree.leaves(state.actor_opt_state))
                         + len(jax.tree.leaves(state.critic_opt_state))))
    drift = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                for part in ("actor_params", "critic_params")
                for a, b in zip(jax.tree.leaves(getattr(final[False], part)), jax.tree.leaves(getattr(final[True], part))))
    text = "\n".join([
        f"# sgd_step: Adam per leaf vs sac.flat_optimizer ({device_name()})", "",
        f"Preset `{args.preset}`, batch {base.sac.batch_size}; median of {args.reps} synchronised calls.", "",
        table(rows, ["optimizer", "fusions", "entry_ops", "opt_state_leaves", "step_ms"]), "",
        f"Largest parameter difference between the two after {args.steps} identical steps: {drift:.2e}.", ""])
    print(text)
    write_json(args.out, dict(device=device_name(), preset=args.preset, rows=rows, param_drift=drift))
    write_text(args.md, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
