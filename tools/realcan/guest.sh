#!/usr/bin/env bash
# Runs inside the VM that tools/realcan/vm-run.sh boots (as the guest's root): loads the
# kernel's CAN modules, brings up vcan0 (the HIL I/O link) and vcan1 (the microgrid CAN),
# logs the kernel and link details, runs the given command and leaves its exit status in
# OUT/status. The VM shares only OUT (vng --rwdir) back to the host writably, and vng's
# own exit status says nothing (255 without the guest's virtio ports), so OUT/guest.log
# and OUT/status are the only way the result reaches the host.
#
#   guest.sh OUT COMMAND [ARG...]
set -uo pipefail

OUT="$1"
shift
LOG="$OUT/guest.log"
REPO="$(cd "$(dirname "$0")/../.." && pwd)"

say() { printf 'realcan guest: %s\n' "$*"; }

finish() {
    # Written last and renamed into place, so the host never reads a half-written status.
    printf '%s\n' "$1" >"$OUT/status.tmp" && mv "$OUT/status.tmp" "$OUT/status"
    sync
    exit 0
}

fail() {
    say "FAILED at step \"$1\""
    finish 125
}

setup_links() {
    modprobe -a vcan can can_raw can_bcm can_isotp || fail "modprobe vcan can can_raw can_bcm can_isotp"
    for dev in vcan0 vcan1; do
        ip link show "$dev" >/dev/null 2>&1 || ip link add dev "$dev" type vcan || fail "ip link add $dev"
        ip link set up "$dev" || fail "ip link set up $dev"
    done
}

mount_cached_shares() {
    # The read-only copies vm-run.sh added (OUT/shares: "kind source path"), mounted over
    # the same paths: an ext4 image on the virtio disk whose serial is the source, or a 9p
    # share of that tag with a page cache (cache=loose). Python starts several times faster.
    [ -f "$OUT/shares" ] || return 0
    local kind source dir
    while read -r kind source dir; do
        case "$kind" in
            ext4) mount_image "$source" "$dir" ;;
            9p) mount -t 9p -o ro,trans=virtio,version=9p2000.L,cache=loose,msize=524288 "$source" "$dir" \
                || fail "mount the cached share $source on $dir" ;;
            *) fail "read $OUT/shares: unknown kind '$kind' (expected ext4 or 9p)" ;;
        esac
        say "mounted $dir read-only ($kind)"
    done <"$OUT/shares"
}

mount_image() {
    # mount_image SERIAL DIR: the virtio disk with that serial, found in sysfs (no udev here).
    modprobe -a virtio_blk ext4 || fail "modprobe virtio_blk ext4"
    local serial="$1" dir="$2" dev="" _
    for _ in $(seq 100); do
        for block in /sys/block/vd*; do
            [ "$(cat "$block/serial" 2>/dev/null)" = "$serial" ] && dev="/dev/${block##*/}"
        done
        [ -n "$dev" ] && [ -b "$dev" ] && break
        dev=""
        sleep 0.1
    done
    [ -n "$dev" ] || fail "find the virtio disk with serial $serial"
    mount -t ext4 -o ro "$dev" "$dir" || fail "mount $dev ($serial) on $dir"
}

describe() {
    say "kernel $(uname -r) ($(uname -v)), $(nproc) CPUs, $(awk '/MemTotal/ {print $2 " kB"}' /proc/meminfo)"
    say "cpu: $(awk -F': ' '/model name/ {print $2; exit}' /proc/cpuinfo)"
    say "ip -details link show vcan0:"
    ip -details link show vcan0
    say "ip -details link show vcan1:"
    ip -details link show vcan1
}

main() {
    mkdir -p "$OUT" || exit 1
    exec >>"$LOG" 2>&1
    say "booted; output folder $OUT"
    # The project's venv and the guest's sbin (modprobe, ip) before anything else.
    export PATH="$REPO/.venv/bin:/usr/local/sbin:/usr/sbin:/sbin:$PATH"
    mount_cached_shares
    setup_links
    describe
    say "running: $*"
    "$@"
    local status=$?
    say "command exited with status $status"
    finish "$status"
}

main "$@"
