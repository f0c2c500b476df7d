#!/usr/bin/env bash
# One GPU lease call of the Fig. 4 grid (python -m symdex.grid, docs/baselines.md): restore Warp's
# kernel cache, train the runs the grid carried in (runs/fig4) still lacks for BUDGET seconds, one
# process a card, and leave one tar a touched run under $OUT, with the kernel cache as
# $OUT/kernel-cache.tar.xz when this call compiled kernels it lacked. File them back with
# `python -m symdex.grid --unpack FILES_AT` (the same grid arguments).
#
#   bash tools/grid_call.sh BUDGET [symdex.grid ARGS]
#   e.g. bash tools/grid_call.sh 520 --tasks box_lift
#
# BUDGET is the grid's: the kernel cache takes some seconds before and (when it changed) after it.
set -u
budget=$1; shift
out=${OUT:?set OUT to the output folder}
# shellcheck source=tools/kernel_cache.sh
. "$(dirname "$0")/kernel_cache.sh"
restore_kernel_cache
marker=$(mktemp)
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
PYTHONUNBUFFERED=1 python3 -m symdex.grid --time-budget "$budget" --pack "$out" "$@"
status=$?
if [ -n "$(find "$kernel_cache_dir" -type f -newer "$marker" -print -quit)" ]; then
  pack_kernel_cache "$out"
fi
exit $status
