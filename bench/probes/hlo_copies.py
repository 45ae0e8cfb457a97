"""Where the copies of a compiled program run, read off its optimised HLO text (e.g. ``step_profile.py --hlo``).

On GPU, XLA turns each unfused ``copy`` inside a command buffer (CUDA graph) into a graph memcpy node, which the
profiler shows as a ``memcpy32_post``/``memcpy128`` kernel without an op name; the 256-env profile of the training
step on an H100 (bench/results/README.md, step profile) had 3,323 of them per actor step. This script counts every top-level ``copy``/``copy-start`` per computation and multiplies
it by how often that computation runs per call of the entry program: a while body by its ``known_trip_count``
(unknown trip counts count once and are flagged), a conditional's branches once each (an upper bound), called
computations once. Fusion bodies are not walked (a fusion is one kernel).

    python bench/probes/hlo_copies.py $OUT/prof256_hlo.txt.gz --per 50   # copies per actor step (50 per epoch)
    python bench/probes/hlo_copies.py --quick --out /tmp/hlo_copies.json      # on a small program compiled here
"""
from __future__ import annotations

import argparse
import collections
import gzip
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import write_json, write_text  # noqa: E402

HEADER = re.compile(r"^(ENTRY )?%(\S+) \(.*\{$")
INSTR = re.compile(r"^\s*(ROOT )?%(\S+) = .*? ([a-z][a-z0-9\-]*)\((.*)$")
CALLEES = re.compile(r"\b(condition|body|to_apply|calls|true_computation|false_computation)=%([\w.\-]+)")
BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
OP_NAME = re.compile(r'op_name="([^"]*)"')


def parse(text: str):
    """{computation: [(opcode, line)]} and the entry computation's name."""
    comps, entry, current = {}, None, None
    for line in text.splitlines():
        head = HEADER.match(line)
        if head:
            current = head.group(2)
            comps[current] = []
            if head.group(1):
                entry = current
        elif current is not None and line.startswith("}"):
            current = None
        elif current is not None:
            m = INSTR.match(line)
            if m:
                comps[current].append((m.group(3), line))
    return comps, entry


def multiplicities(comps, entry):
    """How often each non-fusion computation runs per entry call, and the while loops of unknown trip count."""
    runs, unknown = collections.Counter(), []

    def visit(name, times):
        runs[name] += times
        for opcode, line in comps.get(name, ()):
            if opcode == "fusion":
                continue
            callees = CALLEES.findall(line)
            branches = BRANCHES.search(line)
            if branches:
                callees += [("branch", b.strip().lstrip("%")) for b in branches.group(1).split(",")]
            trip = TRIP.search(line)
            for role, callee in callees:
                n = times
                if opcode == "while" and role == "body":
                    n = times * (int(trip.group(1)) if trip else 1)
                    if not trip:
                        op = OP_NAME.search(line)
                        unknown.append(op.group(1) if op else callee)
                elif opcode == "while" and role == "condition":
                    n = times * ((int(trip.group(1)) + 1) if trip else 1)
                visit(callee, n)

    visit(entry, 1)
    return runs, unknown


def copies(text: str, per: float = 1.0, top: int = 20) -> dict:
    comps, entry = parse(text)
    runs, unknown = multiplicities(comps, entry)
    rows = []
    for name, times in runs.items():
        found = [line for opcode, line in comps.get(name, ()) if opcode in ("copy", "copy-start")]
        if found:
            ops = (OP_NAME.search(line) for line in found)
            names = collections.Counter(op.group(1).rsplit("/", 1)[0] if op else "(no op name)" for op in ops)
            rows.append(dict(computation=name, copies=len(found), runs=times, per_call=len(found) * times / per,
                             op_names=names.most_common(3)))
    rows.sort(key=lambda r: -r["per_call"])
    return dict(total_per_call=sum(r["per_call"] for r in rows), unknown_trip_loops=unknown, rows=rows[:top])


def small_program_hlo() -> str:
    """The optimised HLO of a small jitted program with a scan (a while loop of known trip count) whose carry is
    transposed every step, compiled on this machine: a check of the parser that needs no GPU."""
    import jax
    import jax.numpy as jnp

    def step(x, _):
        y = jnp.tanh(x.T @ x)
        return y.T + 1.0, jnp.sum(y)

    program = jax.jit(lambda x: jax.lax.scan(step, x, None, length=5))
    return program.lower(jnp.ones((8, 8), jnp.float32)).compile().as_text()


def markdown(r: dict, per: float) -> str:
    lines = [f"copies per call / {per:g}: {r['total_per_call']:.1f}; while loops of unknown trip count "
             f"(counted once): {len(r['unknown_trip_loops'])}", "",
             "| computation | copies | runs per call | copies per call / per | op names (most common) |",
             "|---|---|---|---|---|"]
    for row in r["rows"]:
        names = "; ".join(f"{n} x{c}" for n, c in row["op_names"])
        lines.append(f"| {row['computation'][:50]} | {row['copies']} | {row['runs']:g} | {row['per_call']:.1f} | "
                     f"{names[:160]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("hlo", nargs="?", default=None, help="HLO text, or .gz (not with --quick)")
    p.add_argument("--per", type=float, default=1.0, help="divide by this (e.g. actor steps per epoch)")
    p.add_argument("--top", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="count the copies of a small program compiled here")
    p.add_argument("--out", default=None, help="JSON output")
    p.add_argument("--md", default=None, help="Markdown table output")
    args = p.parse_args(argv)
    if args.quick == (args.hlo is not None):
        p.error("give an HLO file or --quick")
    if args.quick:
        text = small_program_hlo()
    else:
        opener = gzip.open if args.hlo.endswith(".gz") else open
        with opener(args.hlo, "rt") as f:
            text = f.read()
    r = copies(text, args.per, args.top)
    md = markdown(r, args.per)
    print(md)
    write_json(args.out, dict(source=args.hlo or "quick: small scan program", per=args.per, **r))
    write_text(args.md, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
