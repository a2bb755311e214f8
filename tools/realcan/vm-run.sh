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
    # the venv's base Python are given to the guest read-only a second time, mounted by
    # guest.sh over the same paths (listed in OUT/shares as "kind source path"):
    # - as ext4 images on virtio disks when mke2fs is here (built now, in IMAGES, a snapshot
    #   of the folders at boot): no 9p round trip per open or stat at all; under load a
    #   node's imports took 13 s of the guest's CPU instead of 24 s;
    # - else as 9p shares with cache=loose (a page cache, but still a round trip per open).
    # A folder holding OUT is left alone, since the mount would hide OUT's own share.
    SHARE_OPTS=()
    : >"$OUT/shares"
    local dirs=("$REPO") base n=0
    base="$("$REPO/.venv/bin/python" -c 'import sys; print(sys.base_prefix)' 2>/dev/null || true)"
    case "$base" in "" | /usr | /usr/*) ;; *) dirs+=("$base") ;; esac
    local use_images=0
    if [ "${DCMG_REALCAN_SHARES:-image}" = image ] && command -v mke2fs >/dev/null 2>&1; then
        use_images=1
        IMAGES="$(mktemp -d "${TMPDIR:-/tmp}/dcmg-realcan-images.XXXXXX")"
    fi
    for dir in "${dirs[@]}"; do
        case "$OUT/" in "$dir"/*) say "not caching $dir: it holds $OUT"; continue ;; esac
        n=$((n + 1))
        if [ "$use_images" = 1 ] && folder_image "$dir" "$IMAGES/share$n.img"; then
            SHARE_OPTS+=("-drive file=$IMAGES/share$n.img,if=none,id=dcmgblk$n,format=raw,readonly=on"
                "-device virtio-blk-pci,drive=dcmgblk$n,serial=dcmgblk$n")
            printf 'ext4 dcmgblk%s %s\n' "$n" "$dir" >>"$OUT/shares"
        else
            SHARE_OPTS+=("-fsdev local,id=dcmgfs$n,path=$dir,security_model=none,readonly=on,multidevs=remap"
                "-device virtio-9p-pci,fsdev=dcmgfs$n,mount_tag=dcmgfs$n")
            printf '9p dcmgfs%s %s\n' "$n" "$dir" >>"$OUT/shares"
        fi
    done
}

folder_image() {
    # folder_image DIR IMAGE: an ext4 image (sparse, no journal) holding a copy of DIR,
    # sized from DIR's bytes and files with room to spare; false when mke2fs fails.
    local dir="$1" image="$2" started=$SECONDS kib files
    kib=$(du -sk "$dir" | cut -f1)
    files=$(find "$dir" -xdev | wc -l)
    truncate -s "$(((kib * 5 / 4 + 262144) * 1024))" "$image" \
        && mke2fs -q -t ext4 -O ^has_journal -N "$((files * 5 / 4 + 16384))" -d "$dir" "$image" \
        || { say "no image of $dir (mke2fs failed); sharing it by 9p"; rm -f "$image"; return 1; }
    say "image of $dir: $((kib / 1024)) MiB, $files files, built in $((SECONDS - started)) s"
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
        wait "$VM_PID" 2>/dev/null || true
    fi
    [ -z "${IMAGES:-}" ] || rm -rf "$IMAGES"
}

main() {
    VM_PID="" IMAGES=""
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
