#!/usr/bin/env bash
# Issue 6's GPU runs (RESULTS.md) in two device calls on one warm machine, each well inside the 10-minute limit:
#   bash bench/gpu.sh 'train:560:bash bench/table1.sh train 5 4'   # EFN and ResAct on every suite, at once
#   bash bench/gpu.sh 'eval:560:bash bench/table1.sh eval'         # eval.py (all suites, all methods) + RESULTS.md
# train MIN_EFN MIN_RESACT: train.py --preset fast --suite all at 1024 envs, EFN and the ResAct baseline sharing
# the card (memory split 0.55 / 0.35), each under its own --max_minutes (compile included), with the final
# evaluation skipped (--eval_episodes 0: eval.py evaluates the exports). ResAct gets its own bank directory so the
# two processes never write one bank at once. The runs live in /tmp/runs, which a warm machine keeps between
# calls; learning.sh copies their logs, metrics and configs to $OUT.
# eval: eval.py's defaults (base, kNN-RAG, ResAct, EFN Vol=300 and 1000; 150 episodes per task; seed 0), one worker
# per suite, then bench/results_md.py writes $OUT/RESULTS.md.
# TRAIN_FLAGS / EVAL_FLAGS are appended to the train.py / eval.py commands (the last value of a flag wins), e.g. a
# CPU check: TRAIN_FLAGS="--preset smoke --num_envs 16" EVAL_FLAGS="--episodes_per_task 4 --wave_envs 16 --jobs 2"
set -u
OUT=${OUT:-/tmp/out}
case "${1:-}" in
  train)
    efn_minutes=${2:?minutes for EFN}; resact_minutes=${3:?minutes for ResAct}
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.55 bash bench/learning.sh "$efn_minutes" efn-all all --preset fast \
      --eval_episodes 0 ${TRAIN_FLAGS:-} &
    sleep 1
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.35 bash bench/learning.sh "$resact_minutes" resact-all all --preset fast \
      --no_retrieval --eval_episodes 0 --bank_dir /tmp/banks/resact-all ${TRAIN_FLAGS:-}
    wait
    ;;
  eval)
    python3 eval.py --checkpoint /tmp/runs/efn-all --baseline_checkpoints resact=/tmp/runs/resact-all --jobs 4 \
      --out "$OUT/eval" ${EVAL_FLAGS:-} || exit 1
    python3 bench/results_md.py --eval "$OUT/eval/results.json" --train /tmp/runs/efn-all \
      --train /tmp/runs/resact-all --out "$OUT/RESULTS.md"
    ;;
  *)
    echo "usage: bash bench/table1.sh train MIN_EFN MIN_RESACT | eval" >&2; exit 2 ;;
esac
