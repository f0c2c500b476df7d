#!/usr/bin/env bash
# Issue #30's side-by-side row in one GPU lease call: `symdex.bench --policy` first in a checkout of
# the issue's "today's code" carried in as runs/gpu/base, then in this one, on the same card.
#
#   bash tools/baseline_call.sh --make        (here, before the call) write runs/gpu/base: e1d92d1,
#                                             6666980 with the policy mode of symdex.bench and nothing else
#                                             of note (6666980's own bench has no --policy; e1d92d1 also
#                                             exports contact forces at a step's last substep only, which
#                                             makes the baseline faster, not slower)
#   bash tools/baseline_call.sh BASE_S MAIN_S [symdex.bench ARGS for this checkout's rows]
#       e.g. bash tools/baseline_call.sh 180 230 --evaluate --variant "act_graph:runner.ppo.cuda_graph_act=true"
#
# Carry runs/gpu/base and runs/gpu/kernel-cache.tar.xz. Each part gets at most its seconds; the rows
# land as $OUT/base.json and $OUT/main.json (written after every row), the logs beside them.
set -u
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--make" ]; then
  rm -rf runs/gpu/base && mkdir -p runs/gpu/base &&
    git archive e1d92d1 symdex configs policies/box_lift usd pyproject.toml | tar -x -C runs/gpu/base &&
    du -sh runs/gpu/base
  exit
fi
base_s=$1; main_s=$2; shift 2
out=${OUT:?set OUT to the output folder}
[ -d runs/gpu/base/symdex ] || { echo "runs/gpu/base is missing: make it with tools/baseline_call.sh --make and carry it" >&2; exit 2; }
# shellcheck source=tools/kernel_cache.sh
. tools/kernel_cache.sh
restore_kernel_cache
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader 2>/dev/null
# BENCH_DEVICE, BENCH_ENVS, BENCH_REPEATS: for a check of this script on the CPU.
common=(--policy --device "${BENCH_DEVICE:-cuda}" --num-envs "${BENCH_ENVS:-4096}" --repeats "${BENCH_REPEATS:-30}" --iterations 3)
filtered() { grep --line-buffered -v -e "overflow - please increase" -e "To disable the print warning"; }
(cd runs/gpu/base && PYTHONPATH="/opt/gpu-site:$PWD" PYTHONUNBUFFERED=1 timeout -s TERM -k 15 "$base_s" \
  python3 -m symdex.bench "${common[@]}" --json "$out/base.json" 2>&1 | filtered >"$out/base.log")
echo "baseline done at $SECONDS s"
PYTHONUNBUFFERED=1 timeout -s TERM -k 15 "$main_s" python3 -m symdex.bench "${common[@]}" --json "$out/main.json" "$@" 2>&1 |
  filtered >"$out/main.log"
echo "main done at $SECONDS s"
# The rows of the end-to-end tables (a name, then the world count) and any row that failed.
grep -h -E '^\| [^|]+ \| [0-9]+ \||^error:' "$out/base.log" "$out/main.log" | cut -c1-600
pack_kernel_cache "$out"
