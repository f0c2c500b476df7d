#!/usr/bin/env bash
# One GPU lease call of training with a config of configs/: resume every named variant from the newest
# checkpoint carried in under runs/gpu/<name>/, train for BUDGET seconds (SIGTERM then saves a checkpoint),
# and leave each variant's log, newest checkpoint, policy file and newest TensorBoard events under $OUT/<name>/,
# with Warp's kernel cache as $OUT/kernel-cache.tar.xz for the next fresh machine.
#
#   bash tools/gpu_call.sh BUDGET CONFIG NAME[:ARGS] [NAME[:ARGS] ...]
#   e.g. bash tools/gpu_call.sh 480 handover main "std05:--set model.init_std=0.5"
#
# MuJoCo-Warp's own overflow prints are left out of the logs (a few a step once the hands grasp;
# the env logs the share of worlds hit as sim/overflow/*, an evaluation the worlds whose episode
# lost contacts), and the log's last line counts them. ARGS are extra `python -m symdex.train`
# arguments after `--config CONFIG`. Variants run as separate processes on the one GPU, so each gets
# a share of it: compare their env-steps, not their iterations per second against a single run's.
# Fetch with tools/gpu_fetch.sh.
set -u
budget=$1; config=$2; shift 2
out=${OUT:?set OUT to the output folder}
# shellcheck source=tools/kernel_cache.sh
. "$(dirname "$0")/kernel_cache.sh"
restore_kernel_cache
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
pids=()
for variant in "$@"; do
  name=${variant%%:*}
  extra=""; [ "$variant" != "$name" ] && extra=${variant#*:}
  mkdir -p "$out/$name" "runs/gpu/$name"
  # shellcheck disable=SC2086  # ARGS are meant to split into words
  PYTHONUNBUFFERED=1 timeout -s TERM -k 90 "$budget" python3 -m symdex.train --config "$config" \
    --log-dir "runs/gpu/$name" --resume auto $extra 2>&1 |
    awk '/overflow - please increase|To disable the print warning/ { dropped++; next } { print; fflush() }
         END { if (dropped) print "MuJoCo printed " dropped " overflow warning lines, left out of this log" }' \
      >"$out/$name/train.log" &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for variant in "$@"; do
  name=${variant%%:*}
  newest=$(ls -v "runs/gpu/$name/checkpoints"/model_*.pt 2>/dev/null | tail -n 1)
  [ -n "$newest" ] && cp "$newest" "$out/$name/"
  events=$(ls -t "runs/gpu/$name/tensorboard"/events.* 2>/dev/null | head -n 1)
  [ -n "$events" ] && cp "$events" "$out/$name/"
  [ -f "runs/gpu/$name/export/policy.pt" ] && cp "runs/gpu/$name/export/policy.pt" "$out/$name/"
  tail -n 4 "$out/$name/train.log"
done
pack_kernel_cache "$out"
