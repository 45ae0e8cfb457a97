#!/usr/bin/env bash
# The learning check of the training issue: per suite, one train.py run under a wall-time budget, then the
# final deterministic evaluation of EFN and the frozen base policy on the same 1024 reset keys.
#   bash bench/learning.sh MINUTES SUITE [SUITE ...]      (on the GPU, after bench/gpu.sh's install line)
set -u
minutes=$1; shift
OUT=${OUT:-/tmp/out}
for suite in "$@"; do
  start=$(date +%s)
  python3 train.py --suite "$suite" --num_envs 1024 --total_steps 1000000000 --max_minutes "$minutes" \
    --eval_episodes 1024 --checkpoint_every 100000 --run_dir "/tmp/runs/$suite" 2>&1 \
    | grep -v -i warp | tr '\r' '\n' | grep -v "^train:" > "$OUT/train_$suite.log"
  tail -6 "$OUT/train_$suite.log"
  cp "/tmp/runs/$suite/metrics.jsonl" "$OUT/metrics_$suite.jsonl"; cp "/tmp/runs/$suite/eval.json" "$OUT/eval_$suite.json"
  echo "=== $suite done in $(( $(date +%s) - start ))s"
done
