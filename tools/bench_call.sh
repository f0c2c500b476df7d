#!/usr/bin/env bash
# One GPU lease call of `python -m symdex.bench` (BENCHMARKS.md): restore Warp's kernel cache carried
# in as runs/gpu/kernel-cache.tar.xz, run the benchmark with the given arguments for at most BUDGET
# seconds, and leave its rows as $OUT/<TAG>.json (written after every row, so a call cut short keeps
# what it measured), its log as $OUT/<TAG>.log and the kernel cache as $OUT/kernel-cache.tar.xz.
#
#   bash tools/bench_call.sh BUDGET TAG [symdex.bench ARGS]
#   e.g. bash tools/bench_call.sh 400 contact --policy --num-envs 4096 --evaluate \
#          --variant "prim:task_config.env.sim.solver.native_ccd=false"
#
# To put another checkout's code beside this one (the issue's "today's code"), carry its tree as a
# folder and run this script from inside it with PYTHONPATH set to it, in the same call.
set -u
budget=$1; tag=$2; shift 2
out=${OUT:?set OUT to the output folder}
# shellcheck source=tools/kernel_cache.sh
. "$(dirname "$0")/kernel_cache.sh"
restore_kernel_cache
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
# MuJoCo-Warp prints a line per overflowing step; the rows count them (overflow share) instead.
PYTHONUNBUFFERED=1 timeout -s TERM -k 30 "$budget" python3 -m symdex.bench --json "$out/$tag.json" "$@" 2>&1 |
  grep --line-buffered -v -e "overflow - please increase" -e "To disable the print warning" | tee "$out/$tag.log" |
  grep -v '^{"' | cut -c1-600
pack_kernel_cache "$out"
