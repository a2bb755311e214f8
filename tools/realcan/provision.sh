#!/usr/bin/env bash
# Provision what tools/realcan/vm-run.sh needs to boot a Debian kernel under qemu (software
# emulation) with virtme-ng: Debian's qemu, can-utils, busybox-static, kmod, iproute2 and e2fsprogs
# (mke2fs, for the disk images vm-run.sh gives the guest); the
# Debian kernel package unpacked (not installed) into a cache folder, with its uncompressed
# vmlinux and a modules.dep; virtme-ng, pinned, in a tool venv of its own.
#
# Idempotent: every step checks whether its result is already there. A step that fails
# stops the script with a message naming it.
#
#   tools/realcan/provision.sh            # prints the cache folder on its last line
#   DCMG_REALCAN_CACHE=/some/dir tools/realcan/provision.sh
set -euo pipefail

VNG_VERSION="1.42"
CACHE="${DCMG_REALCAN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/dcmg-realcan}"
# vng reads the kernel's version with file(1); xz unpacks the kernel's payload here.
APT_PACKAGES=(qemu-system-x86 can-utils busybox-static kmod iproute2 file xz-utils e2fsprogs)

step() { printf 'realcan provision: %s\n' "$*" >&2; }
fail() { printf 'realcan provision: FAILED at step "%s"\n' "$1" >&2; exit 1; }

as_root() {
    # Root runs apt directly; anyone else needs sudo (CI and the dev machines are root).
    if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi
}

install_apt_packages() {
    local missing=()
    for pkg in "${APT_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'install ok installed' || missing+=("$pkg")
    done
    if [ ${#missing[@]} -eq 0 ]; then
        step "Debian packages present (${APT_PACKAGES[*]})"
        return
    fi
    step "installing Debian packages: ${missing[*]}"
    as_root apt-get update -q >/dev/null || fail "apt-get update"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}" \
        >/dev/null || fail "apt-get install ${missing[*]}"
}

kernel_package() {
    # The versioned image package that the linux-image-amd64 metapackage points at.
    apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}'
}

unpack_kernel() {
    # apt-get download + dpkg-deb -x, never apt-get install: installing pulls in
    # initramfs-tools and udev and rebuilds an initramfs (minutes), and udev slows every boot.
    local pkg="$1" root="$CACHE/kernel"
    if [ -f "$root/.unpacked-$pkg" ]; then
        step "kernel $pkg already unpacked in $root"
        return
    fi
    step "downloading and unpacking $pkg"
    mkdir -p "$CACHE/debs"
    (cd "$CACHE/debs" && apt-get download -q -o APT::Sandbox::User=root "$pkg" >/dev/null) || fail "apt-get download $pkg"
    rm -rf "$root" && mkdir -p "$root"
    dpkg-deb -x "$CACHE/debs/${pkg}"_*.deb "$root" || fail "dpkg-deb -x $pkg"
    touch "$root/.unpacked-$pkg"
}

kernel_release() {
    # The one release folder the package ships under lib/modules.
    local dirs=("$CACHE/kernel/lib/modules/"*)
    [ ${#dirs[@]} -eq 1 ] && [ -d "${dirs[0]}" ] || fail "find the kernel release under $CACHE/kernel/lib/modules"
    basename "${dirs[0]}"
}

extract_vmlinux() {
    # The boot image's payload, xz-decompressed once here, so no boot spends time on it.
    # It sits beside vmlinuz: vng finds the modules by walking up to kernel/lib/modules.
    local release="$1" vmlinuz="$CACHE/kernel/boot/vmlinuz-$1" out="$CACHE/kernel/boot/vmlinux-$1"
    if [ -s "$out" ]; then
        step "uncompressed kernel present: $out"
        return
    fi
    step "extracting the uncompressed vmlinux from $vmlinuz"
    [ -f "$vmlinuz" ] || fail "find $vmlinuz"
    local offset
    # The xz stream's magic bytes (FD 37 7A 58 5A 00) mark where the payload starts.
    offset=$(LC_ALL=C grep -obUaP '\xfd7zXZ\x00' "$vmlinuz" | head -1 | cut -d: -f1)
    [ -n "$offset" ] || fail "find the xz payload in $vmlinuz"
    # xz stops with "trailing garbage" after the stream; the output is complete by then.
    tail -c +"$((offset + 1))" "$vmlinuz" | xz -dc 2>/dev/null >"$out.tmp" || true
    local file_type
    file_type=$(od -An -c -N4 "$out.tmp" | tr -d ' ')
    [ "$file_type" = "177ELF" ] || { rm -f "$out.tmp"; fail "decompress the payload of $vmlinuz to an ELF vmlinux"; }
    mv "$out.tmp" "$out"
}

index_modules() {
    # Debian's package ships no modules.dep (its postinst runs depmod); modprobe -d needs one.
    local release="$1"
    if [ -s "$CACHE/kernel/lib/modules/$release/modules.dep" ]; then
        step "module index present for $release"
        return
    fi
    step "indexing the modules of $release (depmod)"
    depmod -b "$CACHE/kernel" "$release" || fail "depmod -b $CACHE/kernel $release"
}

install_vng() {
    local venv="$CACHE/vng-venv"
    if "$venv/bin/vng" --version 2>/dev/null | grep -q "$VNG_VERSION"; then
        step "virtme-ng $VNG_VERSION present in $venv"
        return
    fi
    step "installing virtme-ng==$VNG_VERSION into $venv"
    python3 -m venv "$venv" || fail "python3 -m venv $venv"
    "$venv/bin/python" -m pip install -q "virtme-ng==$VNG_VERSION" || fail "pip install virtme-ng==$VNG_VERSION"
}

main() {
    mkdir -p "$CACHE" || fail "create the cache folder $CACHE"
    install_apt_packages
    local pkg release
    pkg=$(kernel_package)
    [ -n "$pkg" ] || fail "resolve the kernel package linux-image-amd64 depends on"
    unpack_kernel "$pkg"
    release=$(kernel_release)
    extract_vmlinux "$release"
    index_modules "$release"
    install_vng
    printf '%s\n' "$release" >"$CACHE/release"
    step "ready: kernel $release, cache $CACHE"
    printf '%s\n' "$CACHE"
}

main "$@"
