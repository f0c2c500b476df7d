#!/usr/bin/env bash
# The tests that need CUDA (they skip without it), on a leased GPU machine, whose image has no pytest.
#
#   bash tools/gpu_pytest.sh --make           (here, before the call) pytest's wheels into runs/gpu/wheels
#   bash tools/gpu_pytest.sh [pytest ARGS]    (there, runs/gpu/wheels carried) e.g. tests/test_ppo_runner.py -k cuda
#
# Pure-Python wheels import from their zip files, so nothing is installed on the machine.
set -u
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--make" ]; then
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 -d runs/gpu/wheels \
    pytest pluggy iniconfig packaging && ls runs/gpu/wheels
  exit
fi
wheels=$(ls runs/gpu/wheels/*.whl 2>/dev/null | tr '\n' ':')
[ -n "$wheels" ] || { echo "runs/gpu/wheels is empty: make it with tools/gpu_pytest.sh --make and carry it" >&2; exit 2; }
PYTHONPATH="$wheels${PYTHONPATH:-}" python3 -m pytest -q -p no:cacheprovider "$@"
