"""Fingerprints of the Sinkhorn Pallas kernels' programs, to check on any machine that a refactor leaves them alone.

A Pallas kernel's Triton program is lowered from the jaxpr of its body, so two versions of the code whose kernel
jaxprs print the same compile to the same GPU program. This prints, per shape and variant, a hash of the jaxpr of
``kernels.sinkhorn_score`` (both kernels, source locations stripped). Run it before and after a change and diff:

    python bench/probes/kernel_jaxprs.py > /tmp/before.txt   # ... change efn_jax/kernels.py ...
    python bench/probes/kernel_jaxprs.py | diff /tmp/before.txt -
    python bench/probes/kernel_jaxprs.py --quick --out /tmp/kernel_jaxprs.md   # two shapes, a check of the script

No GPU needed (tracing only). ``--dump DIR`` also writes each jaxpr, to diff the ones whose hash moved; ``--out``
writes the table.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import re
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # bench/, for _util
from _util import write_text  # noqa: E402
from efn_jax.retrieval import kernels  # noqa: E402

# (pairs, tokens, channels, bf16, resident row blocks): the benchmark pair, the default shapes, odd sizes (padding)
CASES = [(4, 256, 32, False, None), (4, 256, 32, False, 2), (4, 256, 32, True, None), (4, 256, 32, True, 1),
         (2, 64, 32, False, None), (2, 64, 32, True, None), (3, 100, 48, False, 0), (3, 100, 48, True, 0),
         (2, 16, 16, False, None), (2, 16, 16, True, None)]


def kernel_jaxpr(pairs: int, tokens: int, channels: int, bf16: bool, resident: int | None) -> str:
    x = jnp.zeros((pairs, tokens, channels), jnp.float32)
    fn = lambda a, b: kernels.sinkhorn_score(a, b, 0.05, 50, bf16=bf16, resident=resident)
    text = str(jax.make_jaxpr(fn)(x, x))
    return re.sub(r"name_and_src_info=[^\n]*", "", text)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dump", default=None, metavar="DIR", help="also write each jaxpr there")
    ap.add_argument("--quick", action="store_true", help="the first two shapes only (a check of the script)")
    ap.add_argument("--out", default=None, help="also write the table (Markdown) here")
    args = ap.parse_args(argv)
    lines = ["| pairs | tokens | channels | bf16 | resident | sha256[:16] | chars |", "|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for case in CASES[:2] if args.quick else CASES:
        text = kernel_jaxpr(*case)
        if args.dump:
            os.makedirs(args.dump, exist_ok=True)
            with open(os.path.join(args.dump, "jaxpr_" + "_".join(map(str, case)) + ".txt"), "w") as f:
                f.write(text)
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        lines.append("| " + " | ".join(map(str, case)) + f" | {digest} | {len(text)} |")
        print(lines[-1], flush=True)
    write_text(args.out, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
