#!/usr/bin/env bash
# The GPU runs behind RESULTS.md (our Table 1), on one machine whose /tmp keeps the runs (/tmp/runs) between commands:
#   bash bench/gpu.sh 'efn:560:bash bench/table1.sh efn 6.5'                                 # first: EFN alone
#   bash bench/gpu.sh 'resact:230:bash bench/table1.sh resact 3' 'eval:330:bash bench/table1.sh eval'   # then these
# or, with the two learners sharing the card (memory split 0.55 / 0.35; each gets about half the card's time):
#   bash bench/gpu.sh 'train:560:bash bench/table1.sh train 6 5' && bash bench/gpu.sh 'eval:560:bash bench/table1.sh eval'
# efn MIN / resact MIN: train.py --preset fast --suite all at 1024 envs (bench/learning.sh) under --max_minutes MIN
# (compile included, bank build not), the final evaluation skipped (--eval_episodes 0: eval.py evaluates the
# exports). Run one after the other, ResAct reuses EFN's offline bank (/tmp/banks); run at once (train), ResAct
# builds its own, so that two processes never write one bank. learning.sh copies logs, metrics and configs to $OUT.
# eval: eval.py's defaults (base, kNN-RAG, ResAct, EFN Vol=300 and 1000; 150 episodes per task; seed 0), one worker
# per suite, then bench/results_md.py writes $OUT/RESULTS.md.
# TRAIN_FLAGS / EVAL_FLAGS are appended to the train.py / eval.py commands (the last value of a flag wins), e.g. a
# CPU check: TRAIN_FLAGS="--preset smoke --num_envs 16" EVAL_FLAGS="--episodes_per_task 4 --wave_envs 16 --jobs 2"
set -u
OUT=${OUT:-/tmp/out}
train() {  # train NAME MINUTES BANK_DIR [train.py flags ...]
  local name=$1 minutes=$2 bank=$3; shift 3
  EVAL_EPISODES=0 bash bench/learning.sh "$minutes" "$name" all --preset fast --bank_dir "$bank" "$@" ${TRAIN_FLAGS:-}
}
case "${1:-}" in
  efn) train efn-all "${2:?minutes}" /tmp/banks/all ;;
  resact) train resact-all "${2:?minutes}" /tmp/banks/all --no_retrieval ;;
  train)
    efn_minutes=${2:?minutes for EFN}; resact_minutes=${3:?minutes for ResAct}
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.55 train efn-all "$efn_minutes" /tmp/banks/all &
    sleep 1
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.35 train resact-all "$resact_minutes" /tmp/banks/resact-all --no_retrieval
    wait
    ;;
  eval)
    python3 eval.py --checkpoint /tmp/runs/efn-all --baseline_checkpoints resact=/tmp/runs/resact-all --jobs 4 \
      --out "$OUT/eval" ${EVAL_FLAGS:-} || exit 1
    python3 bench/results_md.py --eval "$OUT/eval/results.json" --train /tmp/runs/efn-all \
      --train /tmp/runs/resact-all --out "$OUT/RESULTS.md"
    ;;
  *)
    echo "usage: bash bench/table1.sh efn MIN | resact MIN | train MIN_EFN MIN_RESACT | eval" >&2; exit 2 ;;
esac
