#!/usr/bin/env bash
# The learning check: one train.py run under a wall-time budget, then train.py's final deterministic evaluation of
# EFN and of the frozen base policy on the same 1024 reset keys.
#   bash bench/learning.sh MINUTES NAME SUITE [train.py flags ...]   (on the GPU, after bench/gpu.sh's install)
# writes $OUT/train_NAME.log, $OUT/metrics_NAME.jsonl, $OUT/eval_NAME.json and $OUT/config_NAME.json. The log is
# written unbuffered (sed -u, grep --line-buffered), so a run killed at its time limit keeps what it printed.
# EVAL_EPISODES (default 1024) sets --eval_episodes; 0 skips the final evaluation.
set -u
minutes=$1; name=$2; suite=$3; shift 3
OUT=${OUT:-/tmp/out}
start=$(date +%s)
python3 train.py --suite "$suite" --num_envs 1024 --total_steps 1000000000 --max_minutes "$minutes" \
  --eval_episodes "${EVAL_EPISODES:-1024}" --checkpoint_every 100000 --run_dir "/tmp/runs/$name" "$@" 2>&1 \
  | sed -u -e 's/\r/\n/g' | grep --line-buffered -v -i -e warp -e "^train:" > "$OUT/train_$name.log"
tail -4 "$OUT/train_$name.log"
cp "/tmp/runs/$name/metrics.jsonl" "$OUT/metrics_$name.jsonl"; cp "/tmp/runs/$name/eval.json" "$OUT/eval_$name.json"
cp "/tmp/runs/$name/config.json" "$OUT/config_$name.json"
echo "=== $name ($suite) done in $(( $(date +%s) - start ))s"
