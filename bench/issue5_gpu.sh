#!/usr/bin/env bash
# The GPU runs still open for issue 5 (throughput table) and issue 7 (end to end), in the order they matter, through
# bench/gpu.sh (device machine, repo root; carry [".whl"]). Each part fits one device call (timeout_s 580):
#   bash bench/issue5_gpu.sh small     # learner stream 1 vs 0 at 256 envs, then train_throughput 256 and 1024 with
#                                      # the faster one, then raw stepping with/without while-loop command buffers
#                                      # (results.tgz: prof256.*, tt.json, tt.md, cb_off.json, cb_on.json)
#   bash bench/issue5_gpu.sh mid       # small without the 1024 row (timeout_s 370)
#   bash bench/issue5_gpu.sh prof      # the stream comparison and the command-buffer check (timeout_s 260)
#   bash bench/issue5_gpu.sh row       # the 256-env row with learner_stream=1 (EFN again with 0 if that fails), and
#                                      # the command-buffer check (250)
#   bash bench/issue5_gpu.sh one       # the 256-env row with learner_stream=1 alone (timeout_s 130; needs >~320 s left)
#   bash bench/issue5_gpu.sh large     # train_throughput 4096 with the stream given as $STREAM (default 0), then
#                                      # the ring replay's insert time
#   bash bench/issue5_gpu.sh low       # for ~430 s: the 256-env row with learner_stream=1, issue7's Sinkhorn part, the profile
#   bash bench/issue5_gpu.sh issue7    # issue 7 (~190 s): Sinkhorn at 256 pairs of 256 x 4096 with the bfloat16-resident
#                                      # iteration kernels, then retrieval at N=1e6, d=256 with the padded-query matmul
#   bash bench/issue5_gpu.sh warp      # issue 7: raw stepping and EFN training at 256 envs on MJX's Warp backend,
#                                      # then on JAX, in one call; first the three warp-lang stash calls of
#                                      # bench/warp_wheel.sh on the same warm machine (this call carries .whl)
# Compiles go to /tmp/jaxcache, where the 256-env row can find the profile's programs (same jit, 50 steps per
# epoch; whether it does is not checked).
set -u
PICK='$(python3 bench/step_profile.py --pick_stream $OUT/prof256.json || echo 0)'
# raw mjx.step at 256 envs with XLA's default command buffers, then with while loops and conditionals as CUDA-graph
# nodes: without them each iteration of MJX's solver loop copies its predicate to the host and waits for the GPU
# (under vmap the line search's conds are selects; the solver loop is the only one of unknown trip count)
EV="python3 bench/env_throughput.py --num_envs 256 --loops raw --decisions 10 --repeats 3"
CB="$EV --out \$OUT/cb_off.json && XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL $EV --out \$OUT/cb_on.json"
TT="python3 bench/train_throughput.py --bank_dir /tmp/bank --cache_dir /tmp/jaxcache --skip_split --seconds 6"
PROF="prof:200:python3 bench/step_profile.py --num_envs 256 --bank_dir /tmp/bank --steps_per_epoch 50 \
--set train.learner_stream=1 --compare_stream 0 --timed_epochs 2 --traced_epochs 1 --out \$OUT/prof256.json --md \$OUT/prof256.md \
--hlo \$OUT/prof256_hlo.txt.gz"
SIM="sim:100:python3 bench/similarity.py --first_only --out \$OUT/sim.json"
tt256() { echo "tt256:105:$TT --num_envs 256 --set train.learner_stream=$1 --out \$OUT/tt.json --md \$OUT/tt.md"; }
# the same row with stream 0, run only when tt256's EFN part with the learner stream failed or left no tt.json
EFN_FAILED="python3 -c \"import json, sys; rows = json.load(open('\$OUT/tt.json'))['rows']; \
sys.exit(0 if not rows or 'error' in rows[0].get('efn', {'error': 1}) else 1)\" 2>/dev/null || test ! -s \$OUT/tt.json"
TT0="tt256s0:105:if $EFN_FAILED; then $TT --num_envs 256 --set train.learner_stream=0 \
--out \$OUT/tt_s0.json --md \$OUT/tt_s0.md; else echo the learner stream ran, no fallback; fi"
case "${1:-}" in
  small)
    bash bench/gpu.sh "$PROF" "$(tt256 "$PICK")" \
      "tt1024:215:$TT --num_envs 1024 --append --set train.learner_stream=$PICK --out \$OUT/tt.json --md \$OUT/tt.md" \
      "cb:40:$CB" ;;
  mid)  # small without the 1024 row, for a call that must fit ~370 s
    bash bench/gpu.sh "$PROF" "$(tt256 "$PICK")" "cb:40:$CB" ;;
  prof)  # the stream comparison and the command-buffer check only (~260 s)
    bash bench/gpu.sh "$PROF" "cb:40:$CB" ;;
  row)  # the 256-env row with the learner stream on (with stream 0 if that fails), the command-buffer check (~250 s)
    bash bench/gpu.sh "$(tt256 1)" "$TT0" "cb:40:$CB" ;;
  one)  # the 256-env row alone (105 s); a start for it was refused at 314 s of device time left (session 17)
    bash bench/gpu.sh "$(tt256 1)" ;;
  large)
    bash bench/gpu.sh "tt4096:540:$TT --num_envs 4096 --set train.learner_stream=${STREAM:-0} --out \$OUT/tt4096.json \
--md \$OUT/tt4096.md" \
      "ins:25:python3 bench/replay_insert.py --num_envs 256,1024 --out \$OUT/replay_insert.json --md \$OUT/replay_insert.md" ;;
  low)  # for ~430 s: the 256-env row with the learner stream on, the bfloat16 Sinkhorn kernels, then the profile
    bash bench/gpu.sh "$(tt256 1)" "$SIM" "$PROF" ;;
  issue7)
    bash bench/gpu.sh "$SIM" "ret:70:python3 bench/retrieval.py --sizes 1000000 --dims 256 --out \$OUT/ret.json" ;;
  warp)  # Warp's first compile builds its CUDA kernels (101 s on an H100), hence the longer limit
    bash bench/gpu.sh "winst:40:bash bench/warp_wheel.sh install" \
      "ttwarp:300:$TT --num_envs 256 --skip_brax --physics warp --out \$OUT/tt_warp.json --md \$OUT/tt_warp.md" \
      "ttjax:150:$TT --num_envs 256 --skip_brax --out \$OUT/tt_jax.json --md \$OUT/tt_jax.md" ;;
  *)
    echo "usage: bash bench/issue5_gpu.sh small | mid | prof | row | one | low | large | issue7 | warp" >&2; exit 2 ;;
esac
