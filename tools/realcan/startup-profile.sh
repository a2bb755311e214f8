#!/usr/bin/env bash
# Where a process's start-up goes under emulation: runs each process kind's import path
# (`dcmg node|plant|up --help`, which imports what the process imports before it runs)
# with python -X importtime, and records CPU and wall seconds per kind. Run it inside the
# VM, with OUT the VM's writable folder:
#
#   tools/realcan/vm-run.sh --out /tmp/prof -- tools/realcan/startup-profile.sh /tmp/prof
#
# Leaves OUT/importtime-KIND.txt (python's own table) and OUT/startup.tsv (kind, exit
# status, user s, system s, wall s); tools/realcan/importtime-top.py summarises a table.
set -uo pipefail

OUT="$1"
REPO="$(cd "$(dirname "$0")/../.." && pwd)"
PY="$REPO/.venv/bin/python"
export NUMBA_CACHE_DIR="$OUT/numba" NUMBA_CPU_NAME=generic MPLCONFIGDIR="$OUT/mpl"

profile() {
    # profile KIND ARG...: one python start with the given arguments.
    local kind="$1"
    shift
    /usr/bin/time -f "$kind\t%x\t%U\t%S\t%e" -a -o "$OUT/startup.tsv" \
        "$PY" -X importtime "$@" >/dev/null 2>"$OUT/importtime-$kind.txt"
    printf 'realcan profile: %s\n' "$(tail -n 1 "$OUT/startup.tsv")"
}

mkdir -p "$OUT/mpl"
: >"$OUT/startup.tsv"
profile python -c pass
profile node -m dcmg node --help
profile plant -m dcmg plant --help
profile up -m dcmg up --help
