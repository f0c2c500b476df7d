#!/usr/bin/env bash
# After a tools/gpu_call.sh call: file what came back (the device tool's files_at folder) into
# runs/gpu/, where the next call resumes from: checkpoints, policy file, TensorBoard events, logs, kernel cache.
#   bash tools/gpu_fetch.sh FILES_AT
set -eu
src=$1
for dir in "$src"/*/; do
  name=$(basename "$dir")
  mkdir -p "runs/gpu/$name/checkpoints" "runs/gpu/$name/tensorboard" "runs/gpu/$name/logs"
  for f in "$dir"model_*.pt; do [ -e "$f" ] && cp "$f" "runs/gpu/$name/checkpoints/"; done
  for f in "$dir"events.*; do [ -e "$f" ] && cp -n "$f" "runs/gpu/$name/tensorboard/"; done
  [ -e "$dir/policy.pt" ] && mkdir -p "runs/gpu/$name/export" && cp "$dir/policy.pt" "runs/gpu/$name/export/"
  [ -e "$dir/train.log" ] && cp "$dir/train.log" "runs/gpu/$name/logs/train-$(date -u +%Y%m%dT%H%M%S).log"
done
[ -e "$src/kernel-cache.tar.xz" ] && cp "$src/kernel-cache.tar.xz" runs/gpu/
du -sh runs/gpu
