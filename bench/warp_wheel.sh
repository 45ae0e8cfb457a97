#!/usr/bin/env bash
# Carries warp-lang (MJX's Warp backend; a 142 MiB wheel, more than one remote command may carry) to a remote GPU
# machine in three parts, which wait in the machine's /tmp until all have arrived:
#   bash bench/warp_wheel.sh split          # here: download warp-lang==1.18.0, cut it into .warp/1 .warp/2 .warp/3
#   bash bench/warp_wheel.sh stash          # remote, once per part (each carrying one .warp/N): keep it in /tmp
#   bash bench/warp_wheel.sh install        # remote, after all parts: join, check sha256, install into /tmp/site
# The remote commands must run one after the other on the same machine (its /tmp holds the parts); then
#   bash bench/gpu_queue.sh warp           # installs it itself when the parts are there
set -eu
WHEEL=warp_lang-1.18.0-py3-none-manylinux_2_28_x86_64.whl  # mujoco-mjx 3.17's [warp] extra pins 1.18.0
PARTS=/tmp/warp-parts
case "${1:-}" in
  split)
    rm -rf .warp && mkdir -p .warp/dl
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
      --platform manylinux_2_28_x86_64 -d .warp/dl warp-lang==1.18.0
    (cd .warp/dl && sha256sum "$WHEEL" > ../SHA256 && split -n 3 -d -a 1 "$WHEEL" part.)
    for i in 0 1 2; do mkdir -p ".warp/$((i + 1))"; mv ".warp/dl/part.$i" ".warp/$((i + 1))/"; cp .warp/SHA256 ".warp/$((i + 1))/"; done
    rm -rf .warp/dl; du -sh .warp/*/ ;;
  stash)
    mkdir -p "$PARTS"
    for dir in .warp/*/; do cp "$dir"part.* "$PARTS/"; cp -f "$dir"SHA256 "$PARTS/SHA256"; done
    ls -la "$PARTS" ;;
  install)
    cat "$PARTS"/part.0 "$PARTS"/part.1 "$PARTS"/part.2 > "$PARTS/$WHEEL"
    (cd "$PARTS" && sha256sum -c SHA256)
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site "$PARTS/$WHEEL" ;;
  *)
    echo "usage: bash bench/warp_wheel.sh split | stash | install" >&2; exit 2 ;;
esac
