#!/usr/bin/env bash
# Boot the Debian kernel that tools/realcan/provision.sh unpacked, under qemu with software
# emulation (this machine's KVM cannot run it), with this machine's filesystem shared
# read-only by virtme-ng; inside, tools/realcan/guest.sh brings up vcan0 and vcan1 and runs
# COMMAND. OUT is the one folder the VM can write: it receives guest.log (everything the
# guest printed) and status (COMMAND's exit status), and console.log has the kernel's.
#
#   tools/realcan/vm-run.sh --out DIR [--cpus 2] [--memory 4G] [--timeout 900] -- COMMAND [ARG...]
#
# COMMAND runs in the current folder (the host's filesystem is the guest's). Prints guest.log
# and exits with COMMAND's status; 124 when the VM ran out of time, 125 when the guest failed
# before COMMAND ran, 126 when the VM did not report at all.
set -euo pipefail

HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
CACHE="${DCMG_REALCAN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/dcmg-realcan}"
OUT="" CPUS=2 MEMORY=4G TIMEOUT=900

say() { printf 'realcan vm: %s\n' "$*" >&2; }
fail() { say "FAILED at step \"$1\""; exit "${2:-126}"; }

parse_args() {
    while [ $# -gt 0 ]; do
        case "$1" in
            --out) OUT="$2"; shift 2 ;;
            --cpus) CPUS="$2"; shift 2 ;;
            --memory) MEMORY="$2"; shift 2 ;;
            --timeout) TIMEOUT="$2"; shift 2 ;;
            --) shift; COMMAND=("$@"); return ;;
            *) fail "parse arguments: unknown option $1 (usage: vm-run.sh --out DIR [...] -- COMMAND)" 2 ;;
        esac
    done
    fail "parse arguments: no COMMAND after --" 2
}

check_provisioned() {
    [ -s "$CACHE/release" ] || fail "find a provisioned kernel in $CACHE (run tools/realcan/provision.sh)"
    RELEASE="$(cat "$CACHE/release")"
    KERNEL="$CACHE/kernel/boot/vmlinux-$RELEASE"
    VNG="$CACHE/vng-venv/bin/vng"
    [ -s "$KERNEL" ] || fail "find $KERNEL (run tools/realcan/provision.sh)"
    [ -x "$VNG" ] || fail "find $VNG (run tools/realcan/provision.sh)"
}

boot() {
    # -cpu Nehalem: numpy 2.x wheels need SSE4.2/POPCNT, which qemu64 lacks; max is slower.
    # --force-9p: Debian 12's virtiofsd is too old for vng, which would try it first and fall back.
    # --verbose: the kernel's messages go to console.log, the only trace of a failed boot.
    # mitigations=off: a throwaway test guest; on the emulated Nehalem the guest kernel would
    # isolate its page tables (KPTI) and every syscall then flushes the emulator's TLB. A node
    # process started in 10.2 s instead of 12.5 s, `python -c pass` in 1.1 s instead of 1.5 s.
    local guest_cmd
    guest_cmd="$(printf '%q ' "$HERE/guest.sh" "$OUT" "${COMMAND[@]}")"
    cached_shares
    say "booting $RELEASE (TCG, $CPUS vCPUs, $MEMORY, timeout ${TIMEOUT}s); output in $OUT"
    local started=$SECONDS rc=0
    # vng's own exit status is 255 whatever happened inside: only OUT/status counts.
    # timeout runs in a process group of its own (vng, virtme-run and qemu with it), so
    # stop_vm can end exactly that group if this script is stopped first.
    PATH="$CACHE/vng-venv/bin:$PATH" timeout --kill-after=20 "$TIMEOUT" \
        "$VNG" --run "$KERNEL" --disable-kvm --force-9p --cpus "$CPUS" --memory "$MEMORY" \
        --append "mitigations=off" --qemu-opts="-cpu Nehalem ${SHARE_OPTS[*]}" --rwdir "$OUT" --cwd "$PWD" --verbose --exec "$guest_cmd" \
        >"$OUT/console.log" 2>&1 </dev/null &
    VM_PID=$!
    wait "$VM_PID" || rc=$?
    VM_PID=""
    say "VM stopped after $((SECONDS - started)) s"
    [ "$rc" -ne 124 ] || { report; fail "run the guest within ${TIMEOUT}s" 124; }
}

cached_shares() {
    # vng's root share is 9p without a page cache: every file read is a round trip through
    # the emulator, and Python start-up reads thousands. The repository (with its venv) and
    # the venv's base Python get a second, read-only 9p share each, which guest.sh mounts
    # over the same path with cache=loose (listed in OUT/shares). A folder holding OUT is
    # left alone, since the mount would hide OUT's own share.
    SHARE_OPTS=()
    : >"$OUT/shares"
    local dirs=("$REPO") base n=0
    base="$("$REPO/.venv/bin/python" -c 'import sys; print(sys.base_prefix)' 2>/dev/null || true)"
    case "$base" in "" | /usr | /usr/*) ;; *) dirs+=("$base") ;; esac
    for dir in "${dirs[@]}"; do
        case "$OUT/" in "$dir"/*) say "not caching $dir: it holds $OUT"; continue ;; esac
        n=$((n + 1))
        SHARE_OPTS+=("-fsdev local,id=dcmgfs$n,path=$dir,security_model=none,readonly=on,multidevs=remap"
            "-device virtio-9p-pci,fsdev=dcmgfs$n,mount_tag=dcmgfs$n")
        printf 'dcmgfs%s %s\n' "$n" "$dir" >>"$OUT/shares"
    done
}

report() {
    [ -f "$OUT/guest.log" ] && cat "$OUT/guest.log"
    return 0
}

stop_vm() {
    # Only the group that timeout leads (its pgid is its pid): never anything else.
    if [ -n "${VM_PID:-}" ] && kill -0 "$VM_PID" 2>/dev/null; then
        say "stopping the VM (process group $VM_PID)"
        kill -TERM -- "-$VM_PID" 2>/dev/null || true
    fi
}

main() {
    VM_PID=""
    trap stop_vm EXIT
    trap 'exit 143' TERM INT HUP
    parse_args "$@"
    [ -n "$OUT" ] || fail "parse arguments: --out DIR is required" 2
    check_provisioned
    mkdir -p "$OUT" || fail "create $OUT"
    OUT="$(cd "$OUT" && pwd)"
    rm -f "$OUT/status" "$OUT/status.tmp" "$OUT/guest.log" "$OUT/console.log" "$OUT/shares"
    boot
    report
    if [ ! -s "$OUT/status" ]; then
        say "the guest left no status; the last lines of $OUT/console.log:"
        tail -n 30 "$OUT/console.log" >&2 || true
        fail "boot the VM and run tools/realcan/guest.sh" 126
    fi
    exit "$(cat "$OUT/status")"
}

main "$@"
